"""The sweep report (``kbr-report``): a self-contained page with every seed, its spread and what is
significant, and the same panels as a W&B report."""
