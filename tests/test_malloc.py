"""kbr.malloc.keep_freed_memory: freed blocks are reused (fewer page faults per loss step), the
numbers unchanged."""
import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="glibc's mallopt only")

PROBE = r"""
import json, resource, sys, torch
applied = None
if sys.argv[1] == "1":
    from kbr.malloc import keep_freed_memory
    applied = keep_freed_memory()
from kbr.losses import photometric_loss
torch.manual_seed(0)
a = torch.rand(32, 3, 96, 160, requires_grad=True)
b = torch.rand(32, 3, 96, 160)
def step():
    a.grad = None
    loss = photometric_loss(a, b).mean()
    loss.backward()
    return loss
for _ in range(2):
    step()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(4):
    loss = step()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 4
print(json.dumps({"applied": applied, "faults": faults, "loss": float(loss), "grad": float(a.grad.abs().sum())}))
"""


def probe(tuned: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, "1" if tuned else "0"], capture_output=True, text=True,
                         check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_keep_freed_memory_cuts_page_faults_and_keeps_the_numbers():
    default, tuned = probe(False), probe(True)
    assert tuned["applied"] is True
    # The default allocator maps each step's 1.8 MB maps afresh and faults every page in again.
    assert tuned["faults"] < 0.7 * default["faults"], (tuned, default)   # measured: 0.44-0.51
    assert tuned["loss"] == default["loss"] and tuned["grad"] == default["grad"]
