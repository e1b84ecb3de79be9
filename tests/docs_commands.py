"""The shell commands the documentation shows, taken from the text itself, and how to run them as typed.

Where commands come from:

- every fenced ```bash block of ``README.md``, ``docs/*.md``, ``sweeps/README.md`` and
  ``docker/README.md``: one command per complete shell statement (continuation lines and
  ``for ...; do ... done`` bodies belong to their statement);
- the usage comments of ``kbr/conf/**/*.yaml``: comment lines indented by two or more spaces after
  the ``#`` that start with ``python``, ``kbr-`` or ``sbatch`` (and their ``\\`` continuations).

What the text itself says about a command (trailing comments):

- ``# needs: <what>`` — it cannot run on a machine without that (``internet``, ``docker``,
  ``apptainer``, ``gpu``); the harness skips it and says why;
- ``-> <path>`` anywhere in the trailing comment — a file or folder the command promises (a shell
  glob, relative to the working directory, variables allowed); the harness checks it exists after.

Commands run in order, one fresh copy of the repository per documentation file (a user reading it
top to bottom), with the variables that earlier lines of the same file assigned (``RUN=...``), valued
as when those lines ran.
"""
from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC_GLOBS = ("README.md", "docs/*.md", "sweeps/README.md", "docker/README.md")
CONF_GLOB = "kbr/conf/**/*.yaml"

#: reasons that do not count against the skip budget (no daemon or accelerator on CI machines)
EXCLUDED_NEEDS = ("docker", "apptainer", "gpu")

_FENCE = re.compile(r"^```\s*(\w*)\s*$")
_CONF_USAGE = re.compile(r"^#\s{2,}((?:python|kbr-|sbatch)\S*\s.*|(?:python|kbr-)\S*)$")
_NEEDS = re.compile(r"#\s*needs:\s*([^#]+?)\s*$")
_PROMISE = re.compile(r"->\s*(\S*[/.]\S*)")
_ASSIGNMENT = re.compile(r"^([A-Za-z_]\w*)=(\$\(.*\)|\"[^\"]*\"|'[^']*'|[^\s;&|]*)\s*(#.*)?$")


@dataclasses.dataclass(frozen=True)
class Command:
    file: str          # relative to the repository
    line: int          # 1-based line of the command's first line
    text: str          # as typed (continuation lines included)
    needs: str | None  # what it needs that CI machines lack, from `# needs:`
    promises: tuple[str, ...]   # paths it promises, from `-> path`

    @property
    def id(self) -> str:
        return f"{self.file}:{self.line}"

    @property
    def assigns(self) -> str | None:
        """The variable a plain assignment line (``RUN=...``) sets, else None."""
        m = _ASSIGNMENT.match(self.text.strip())
        return m.group(1) if m else None

    @property
    def code(self) -> str:
        """The command without its trailing comments."""
        return "\n".join(x[: len(x) - len(_comment_of(x))] if _comment_of(x) else x for x in self.text.splitlines())

    @property
    def needs_slurm(self) -> bool:
        t = self.code
        return ("hydra/launcher=slurm" in t or re.search(r"(^|[\s(])(sbatch|squeue|scontrol)\s", t) is not None
                or ("--slurm-after" in t and "--dry-run" not in t))


def _comment_of(line: str) -> str:
    """The trailing comment of a shell line (a `#` that starts a word outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[i:]
    return ""


def _complete(text: str) -> bool:
    if text.rstrip().endswith("\\"):
        return False
    return subprocess.run(["bash", "-n", "-c", text], capture_output=True).returncode == 0


def _make(file: str, line: int, lines: list[str]) -> Command:
    comments = [_comment_of(x) for x in lines]
    needs = next((m.group(1) for c in comments if (m := _NEEDS.search(c))), None)
    promises = tuple(p for c in comments for p in _PROMISE.findall(c))
    return Command(file, line, "\n".join(lines), needs, promises)


def _statements(file: str, numbered: list[tuple[int, str]]) -> list[Command]:
    out, pending, start = [], [], 0
    for n, line in numbered:
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if not pending:
            start = n
        pending.append(line)
        if _complete("\n".join(pending)):
            out.append(_make(file, start, pending))
            pending = []
    if pending:
        raise ValueError(f"{file}:{start}: not a complete shell command by the end of its block (a placeholder "
                         f"such as <name> reads as a redirection): {pending!r}")
    return out


def markdown_commands(path: Path, root: Path = ROOT) -> list[Command]:
    rel = str(path.relative_to(root))
    out, block, lang = [], None, None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        m = _FENCE.match(line)
        if m and block is None:
            block, lang = [], m.group(1)
        elif m and block is not None:
            if lang in ("bash", "sh", "shell"):
                out += _statements(rel, block)
            block = None
        elif block is not None:
            block.append((n, line))
    if block is not None:
        raise ValueError(f"{rel}: unclosed code fence")
    return out


def conf_commands(path: Path, root: Path = ROOT) -> list[Command]:
    rel = str(path.relative_to(root))
    lines = path.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _CONF_USAGE.match(lines[i].strip())
        if not m:
            i += 1
            continue
        start, body = i + 1, [m.group(1)]
        while body[-1].rstrip().endswith("\\") and i + 1 < len(lines):
            i += 1
            body.append(lines[i].strip().lstrip("#").strip())
        out.append(_make(rel, start, body))
        i += 1
    return out


def documented_commands(root: Path = ROOT) -> list[Command]:
    files = sorted({p for g in DOC_GLOBS for p in root.glob(g)})
    out = [c for f in files for c in markdown_commands(f, root)]
    for f in sorted(root.glob(CONF_GLOB)):
        if not f.is_symlink():
            out += conf_commands(f, root)
    return out


def script_for(cmd: Command, values: dict[str, str], value_file: str | None = None) -> str:
    """The bash script that runs ``cmd`` as typed, with the variables earlier lines of its file set
    (``values``: their values when those lines ran, as in one shell session), then checks what it
    promised. An assignment also writes its value to ``value_file``."""
    import shlex

    lines = ["set -eo pipefail"]
    lines += [f"{k}={shlex.quote(v)}" for k, v in values.items()]
    lines.append(cmd.text)
    if cmd.assigns:
        lines.append(f'[ -n "${cmd.assigns}" ] || {{ echo "docs: {cmd.assigns} is empty" >&2; exit 97; }}')
        if value_file:
            lines.append(f'printf %s "${cmd.assigns}" > {shlex.quote(value_file)}')
    for p in cmd.promises:
        lines.append(f'ls -d -- {p} >/dev/null 2>&1 || {{ echo "docs: promised output missing: {p}" >&2; exit 98; }}')
    return "\n".join(lines) + "\n"
