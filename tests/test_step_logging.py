"""What a training step logs and how often it reads the device: the data-wait metrics, the progress
bar's metric reads."""
import csv
import time

import lightning as L
import pytest
import torch

from kbr.callbacks import DataWaitLog, ProgressBar
from kbr.datamodule import ResumableDataLoader


class SlowItems(torch.utils.data.Dataset):
    def __init__(self, n: int, delay_s: float):
        self.n, self.delay_s = n, delay_s

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        time.sleep(self.delay_s)
        return {"imgs": torch.full((3,), float(i))}


class Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(3, 1)

    def training_step(self, batch, batch_idx):
        loss = self.layer(batch["imgs"]).pow(2).mean()
        self.log("train/loss", loss, prog_bar=True)
        return loss

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def test_data_wait_is_logged_on_logging_steps(tmp_path):
    """A loader that takes 30 ms a batch and a step that takes almost nothing: ``train/data_wait_s``
    is about 0.03 on every logging step (every 2nd of 8), and the wait is most of the wall time."""
    loader = ResumableDataLoader(SlowItems(8, 0.03), batch_size=1, num_workers=0)
    logger = L.pytorch.loggers.CSVLogger(tmp_path, name="", version="")
    trainer = L.Trainer(max_epochs=1, logger=logger, log_every_n_steps=2, callbacks=[DataWaitLog()],
                        enable_progress_bar=False, enable_checkpointing=False, enable_model_summary=False)
    trainer.fit(Tiny(), loader)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    waits = [(int(r["step"]), float(r["train/data_wait_s"])) for r in rows if r.get("train/data_wait_s")]
    fracs = [float(r["train/data_wait_frac"]) for r in rows if r.get("train/data_wait_frac")]
    # Step 1's window holds the first batch only after the start-up batch: steps 1, 3, 5, 7.
    assert [s for s, _ in waits] == [1, 3, 5, 7], waits
    assert all(0.025 < w < 0.2 for _, w in waits), waits
    assert all(0.5 < f <= 1.0 for f in fracs), fracs


@pytest.mark.parametrize("every", [1, 4])
def test_progress_bar_reads_metrics_every_n_steps(tmp_path, monkeypatch, every):
    """Each read of the bar's metrics copies every prog_bar metric to the host: with
    ``metrics_every_n_steps=4`` the 8 training batches read them twice, not 8 times."""
    reads = []
    orig = L.pytorch.callbacks.RichProgressBar.get_metrics
    monkeypatch.setattr(L.pytorch.callbacks.RichProgressBar, "get_metrics",
                        lambda self, t, m: (reads.append(t.global_step), orig(self, t, m))[1])
    loader = ResumableDataLoader(SlowItems(8, 0.0), batch_size=1, num_workers=0)
    trainer = L.Trainer(max_epochs=1, logger=False, callbacks=[ProgressBar(metrics_every_n_steps=every)],
                        enable_checkpointing=False, enable_model_summary=False)
    trainer.fit(Tiny(), loader)
    # Reads after the steps every-th step (global_step counts the steps done), and at the epoch's end.
    assert sorted(set(reads)) == list(range(every, 9, every)) and len(reads) <= 8 // every + 2, reads
