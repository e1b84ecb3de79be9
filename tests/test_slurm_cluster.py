"""The real single-node SLURM cluster (scripts/slurm/start_slurm.sh): jobs run, requeue restarts them,
time limits send the --signal warning before the kill. No mocks; skipped only where the SLURM
packages cannot be installed (see tests/slurm.py)."""
import sys
import textwrap
from datetime import datetime

import pytest

from slurm import (job_info, job_output, queue_job_ids, requeue, sbatch, slurm_cluster,  # noqa: F401
                   wait_for, wait_job, wait_state)

pytestmark = pytest.mark.xdist_group("slurm")   # one xdist worker at a time on the single-node cluster


def _seconds(hms: str) -> int:
    """SLURM's [D-]HH:MM:SS -> seconds."""
    days, _, hms = hms.rpartition("-")
    h, m, s = (int(x) for x in hms.split(":"))
    return int(days or 0) * 86400 + h * 3600 + m * 60 + s


# A process that logs (to the file named by argv[1]) its start and each USR1/TERM it receives, with the
# seconds since its start; it goes on after USR1 and exits on TERM.
SIGNAL_LOGGER = textwrap.dedent("""\
    import os, signal, sys, time
    t0 = time.time()
    log = open(sys.argv[1], "a", buffering=1)
    def note(signum, frame):
        log.write(f"{signal.Signals(signum).name} {time.time() - t0:.1f}\\n")
        if signum == signal.SIGTERM:
            sys.exit(0)
    signal.signal(signal.SIGUSR1, note)
    signal.signal(signal.SIGTERM, note)
    log.write(f"start restart={os.environ.get('SLURM_RESTART_COUNT', '0')}\\n")
    while True:
        time.sleep(0.2)
""")


def test_wrap_job_runs_and_writes_output(slurm_cluster, tmp_path):
    idle = not queue_job_ids()
    jid = sbatch("-o", str(tmp_path / "%j.out"), "-J", "kbr-wrap", wrap='echo "hello from $SLURM_JOB_ID on $(hostname -s)"')
    assert wait_job(jid, timeout=60) == "COMPLETED"
    out = (tmp_path / f"{jid}.out").read_text()
    assert out.strip() == f"hello from {jid} on {slurm_cluster.node}"
    info = job_info(jid)
    assert info["ExitCode"] == "0:0" and info["JobName"] == "kbr-wrap" and info["Partition"] == slurm_cluster.partition
    if idle:   # on an idle node the scheduler starts a job within about a second
        latency = datetime.fromisoformat(info["StartTime"]) - datetime.fromisoformat(info["SubmitTime"])
        assert latency.total_seconds() <= 5, info


def test_requeue_restarts_a_running_job(slurm_cluster, tmp_path):
    marker = tmp_path / "runs.txt"
    script = textwrap.dedent(f"""\
        #!/bin/bash
        #SBATCH -J kbr-requeue
        #SBATCH -o {tmp_path}/%j.out
        #SBATCH --open-mode=append
        echo "run restart=${{SLURM_RESTART_COUNT:-0}}" >> {marker}
        if [ "${{SLURM_RESTART_COUNT:-0}}" = 0 ]; then sleep 300; fi
        echo done
        """)
    jid = sbatch(script=script)
    wait_for(lambda: marker.exists() and marker.read_text().strip(), timeout=30, what="the first run to start")
    assert wait_state(jid, {"RUNNING"}, timeout=10) == "RUNNING"
    requeue(jid)
    assert wait_job(jid, timeout=60) == "COMPLETED"
    assert marker.read_text().splitlines() == ["run restart=0", "run restart=1"]
    info = job_info(jid)
    assert info["Restarts"] == "1" and info["Requeue"] == "1"
    assert job_output(jid).strip().endswith("done")


def test_time_limit_warns_with_signal_then_kills(slurm_cluster, tmp_path):
    """--time=1 with a USR1 warning 10 s before the limit: once for the batch process (B:), once for an
    srun step (the way submitit's --signal=USR2@N reaches its worker). Both jobs run side by side.

    slurmctld checks time limits and warnings every 30 s (fixed in SLURM), so the warning comes
    20-50 s after the start (up to 30 s early) and the kill 60-90 s after it. A larger warning time
    (@30 with --time=1) would fire at the first check, possibly before the handler is installed."""
    logger = tmp_path / "signal_logger.py"
    logger.write_text(SIGNAL_LOGGER)
    batch_log, step_log = tmp_path / "batch.log", tmp_path / "step.log"
    batch_job = sbatch(script=f"#!{sys.executable}\n#SBATCH --time=1\n#SBATCH --signal=B:USR1@10\n"
                              f"#SBATCH -o {tmp_path}/%j.out\n" + SIGNAL_LOGGER.replace("sys.argv[1]", repr(str(batch_log))))
    step_job = sbatch("--time=1", "--signal=USR1@10", "-o", str(tmp_path / "%j.out"),
                      wrap=f"srun {sys.executable} {logger} {step_log}")
    for jid in (batch_job, step_job):
        assert wait_job(jid, timeout=150) == "TIMEOUT", job_output(jid)
        assert 60 <= _seconds(job_info(jid)["RunTime"]) <= 100, job_info(jid)
    for log in (batch_log, step_log):
        lines = log.read_text().splitlines()
        assert lines[0] == "start restart=0", lines
        events = [ln.split() for ln in lines[1:]]
        names = [name for name, _ in events]
        assert "SIGUSR1" in names and "SIGTERM" in names, (log.name, lines)
        usr1 = float(events[names.index("SIGUSR1")][1])
        term = float(events[names.index("SIGTERM")][1])
        assert 15 <= usr1 <= 55 and usr1 < term and term >= 55, (log.name, lines)   # warning, then the limit
    assert "DUE TO TIME LIMIT" in job_output(batch_job)
