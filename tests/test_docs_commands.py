"""Every shell command the documentation shows runs as typed (tests/docs_commands.py says which and how).

Each documentation file is read top to bottom in its own fresh copy of the repository, as a user
would: the commands run in order, verbatim, with ``KBR_SMOKE=1`` (every budget shrunk, as documented)
and ``KBR_DATA_DIR`` pointing at small copies of the real datasets' on-disk formats
(tests/doc_fixtures.py). A file whose commands install packages gets its own virtual environment
(on top of the installed ones). SLURM commands run on the suite's real SLURM. Commands marked
``# needs: ...`` in the text are skipped with that reason; the skip budget is checked.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from docs_commands import EXCLUDED_NEEDS, ROOT, Command, documented_commands, script_for

COMMANDS = documented_commands()
TEST_COMMAND = "python -m pytest -q"     # the README's test command: the suite itself, run by .ci/run
TIMEOUT_S = 900
# The command after which a file's checkout is checked (its last one that runs here).
LAST_OF_FILE = {c.file: c.id for c in COMMANDS if not c.needs and c.code.strip() != TEST_COMMAND}
SLURM_FILES = {c.file for c in COMMANDS if c.needs_slurm}


def group_of(cmd: Command) -> str:
    """xdist group: a file's commands run in order in one worker (they share its checkout and
    variables); files that submit SLURM jobs share the "slurm" group with the SLURM tests, so that
    one worker at a time uses the single-node cluster."""
    return "slurm" if cmd.file in SLURM_FILES else f"docs:{cmd.file}"


class DocSession:
    """One documentation file's working copy, environment and progress."""

    def __init__(self, file: str, base: Path, data_dir: Path):
        slug = file.replace("/", "_").replace(".", "_")
        self.work = base / slug / "repo"
        copy_checkout(self.work)
        home = base / slug / "home"
        home.mkdir(parents=True)
        env = {k: v for k, v in os.environ.items() if k not in ("KBR_LOG_DIR", "PYTHONPATH", "KBR_CACHE_DIR")}
        env.update(KBR_SMOKE="1", KBR_DATA_DIR=str(data_dir), HOME=str(home), WANDB_MODE="disabled",
                   PYTHONUNBUFFERED="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
        if any(c.code.lstrip().startswith("pip install") for c in COMMANDS if c.file == file):
            venv = base / slug / "venv"
            subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
            env.update(VIRTUAL_ENV=str(venv), PATH=f"{venv / 'bin'}{os.pathsep}{env['PATH']}")
        self.env = env
        self.values: dict[str, str] = {}     # variables the file's assignment lines set, as they ran
        self.value_file = base / slug / "value"


def copy_checkout(dest: Path) -> None:
    """The repository as a fresh clone of the working tree would have it (tracked files and new
    files git does not ignore), committed, so that `git status` there shows what a command left."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, names):
        src = ROOT / name
        if not (src.exists() or src.is_symlink()):
            continue                           # deleted in the working tree
        dst = dest / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dst)
        else:
            shutil.copy2(src, dst)
    git = ["git", "-c", "user.name=docs", "-c", "user.email=docs@localhost", "-c", "init.defaultBranch=main"]
    for args in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "checkout"]):
        subprocess.run([*git, *args], cwd=dest, check=True, capture_output=True)


@pytest.fixture(scope="session")
def docs_data(tmp_path_factory) -> Path:
    from doc_fixtures import make_data_dir

    return make_data_dir(tmp_path_factory.mktemp("docs_data"))


_SESSIONS: dict[str, DocSession] = {}


@pytest.fixture
def doc_session(request, tmp_path_factory, docs_data):
    cmd: Command = request.getfixturevalue("cmd")
    if cmd.file not in _SESSIONS:
        _SESSIONS[cmd.file] = DocSession(cmd.file, tmp_path_factory.mktemp("docs"), docs_data)
    return _SESSIONS[cmd.file]


def skip_reason(cmd: Command) -> str | None:
    if cmd.needs:
        return f"needs {cmd.needs} (marked in {cmd.id})"
    return None


@pytest.mark.parametrize("cmd", [pytest.param(c, id=c.id, marks=pytest.mark.xdist_group(group_of(c))) for c in COMMANDS])
def test_documented_command(cmd: Command, doc_session: DocSession):
    if cmd.code.strip() == TEST_COMMAND:
        # Running the suite from inside itself would recurse: CI runs exactly this line.
        ci = (ROOT / ".ci" / "run").read_text().splitlines()
        assert TEST_COMMAND in (line.strip() for line in ci), ".ci/run must run the README's test command"
        return
    if reason := skip_reason(cmd):
        pytest.skip(reason)
    if cmd.needs_slurm:
        from slurm import require_slurm

        require_slurm()
    t0 = time.time()
    script = script_for(cmd, doc_session.values, str(doc_session.value_file))
    r = subprocess.run(["bash", "-c", script], cwd=doc_session.work, env=doc_session.env,
                       capture_output=True, text=True, timeout=TIMEOUT_S)
    if cmd.assigns and r.returncode == 0:
        doc_session.values[cmd.assigns] = doc_session.value_file.read_text()
    print(f"{cmd.id}: exit {r.returncode} in {time.time() - t0:.1f} s")
    assert r.returncode == 0, (f"{cmd.id} failed (exit {r.returncode}):\n{cmd.text}\n--- stdout ---\n{r.stdout[-3000:]}"
                               f"\n--- stderr ---\n{r.stderr[-5000:]}")
    if LAST_OF_FILE[cmd.file] == cmd.id:
        assert_checkout_clean(cmd.file, doc_session)


def assert_checkout_clean(file: str, session: DocSession) -> None:
    """Examples write under outputs/ (or data/), never into the repository: after a file's last
    command, `git status` of its checkout is clean."""
    out = subprocess.run(["git", "status", "--porcelain"], cwd=session.work, capture_output=True, text=True).stdout
    assert not out.strip(), f"the commands of {file} left files in the repository:\n{out}"


def test_skip_budget_and_report():
    """Fewer than 10 % of the commands that could run here are skipped (Docker, Apptainer and GPU-only
    commands aside); every skip is listed with its reason."""
    counted = [c for c in COMMANDS if not (c.needs and any(k in c.needs for k in EXCLUDED_NEEDS))]
    skipped = [c for c in counted if c.needs]
    lines = [f"  {c.id}: {skip_reason(c)}" for c in COMMANDS if c.needs]
    print(f"\n{len(COMMANDS)} documented commands, {len(COMMANDS) - sum(bool(c.needs) for c in COMMANDS)} run; skipped:\n"
          + "\n".join(lines))
    assert len(skipped) < 0.1 * len(counted), (f"{len(skipped)} of {len(counted)} runnable-kind commands are "
                                                f"skipped:\n" + "\n".join(lines))
    for c in COMMANDS:
        if c.needs:
            assert any(k in c.needs for k in (*EXCLUDED_NEEDS, "internet")), f"{c.id}: unknown need '{c.needs}'"


def test_extraction_reads_blocks_statements_and_markers(tmp_path):
    """Commands come from the text: fenced bash blocks (not other fences), one per complete statement,
    continuation lines and loop bodies included, `# needs:` and `-> path` read from the comments."""
    from docs_commands import conf_commands, markdown_commands

    md = tmp_path / "doc.md"
    md.write_text("intro `python not_a_block.py`\n```bash\n# a comment line\nA=$(ls -d x | tail -n 1)   # pick one\n"
                  "python train.py seed=1 \\\n    trainer.max_epochs=2   # -> outputs/runs/*/x.yaml\n"
                  "for d in a b; do\n  echo $d\ndone\nwandb sweep s.yaml   # needs: internet\n```\n"
                  "```\nnot bash\n```\n```bash\nkbr-eval --help   # PNG -> JPEG is prose, no path\n```\n")
    cmds = markdown_commands(md, tmp_path)
    assert [c.line for c in cmds] == [4, 5, 7, 10, 16]
    assert cmds[0].assigns == "A" and cmds[1].assigns is None
    assert cmds[1].text.endswith("trainer.max_epochs=2   # -> outputs/runs/*/x.yaml")
    assert cmds[1].promises == ("outputs/runs/*/x.yaml",) and cmds[4].promises == ()
    assert cmds[2].text.splitlines()[-1] == "done" and cmds[3].needs == "internet"
    assert cmds[3].code.strip() == "wandb sweep s.yaml"
    script = script_for(cmds[2], {"A": "x y"})
    assert script.splitlines()[1] == "A='x y'" and "python train.py" not in script
    assert script_for(cmds[0], {}, "/tmp/v").splitlines()[-1] == "printf %s \"$A\" > /tmp/v"
    bad = tmp_path / "bad.md"
    bad.write_text("```bash\nwandb agent <entity>/kbr/<id>\n```\n")
    with pytest.raises(ValueError, match="bad.md:2"):
        markdown_commands(bad, tmp_path)
    conf = tmp_path / "c.yaml"
    conf.write_text("# Usage:\n#   python train.py a=1 \\\n#       b=2\n# `kbr-eval x`: inline, not a usage line\nkey: 1\n")
    (c,) = conf_commands(conf, tmp_path)
    assert (c.line, c.text) == (2, "python train.py a=1 \\\nb=2")
