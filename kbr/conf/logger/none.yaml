# No logger: metrics still reach the progress bar.
