"""The GPU image (docker/): Dockerfile structure, entry point, build-context filter, SLURM script.

No container engine is needed: the Dockerfile is parsed into instructions and checked for what the
cluster relies on (build args and their stage scope, layer order, the package installed from its
wheel, non-root user, absolute exec-form entry point, caches on volumes); the entry point runs here
with a stand-in `python` that prints what it was given, from the checkout and from a copy laid out
as in the image. That the wheel itself carries the configs and runs: tests/test_wheel.py.
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import stat
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.version import Version

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
ENTRYPOINT = DOCKER / "entrypoint.sh"
SBATCH = DOCKER / "kbr.sbatch"
IGNORE = DOCKER / "Dockerfile.dockerignore"
TORCH_CAP = Version("2.14.1")


# --------------------------------------------------------------------------- a small Dockerfile parser
@dataclass
class Instr:
    cmd: str      # upper-case keyword
    args: str     # the rest, continuation lines joined
    line: int     # first line in the file


def parse_dockerfile(text: str) -> list[Instr]:
    """Instructions in order. Comment lines (also between continuation lines) and blank lines are
    skipped; a trailing backslash continues the instruction on the next line."""
    out: list[Instr] = []
    parts: list[str] = []
    start = 0
    for no, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if not parts:
            start = no
        cont = s.endswith("\\")
        parts.append(s[:-1].strip() if cont else s)
        if not cont:
            joined = " ".join(p for p in parts if p)
            cmd, _, args = joined.partition(" ")
            out.append(Instr(cmd.upper(), args.strip(), start))
            parts = []
    assert not parts, "the Dockerfile ends inside a continued instruction"
    return out


def env_pairs(args: str) -> dict[str, str]:
    """`ENV a=1 b="x y"` (or the legacy `ENV a 1`) as a dict."""
    tokens = shlex.split(args)
    if tokens and "=" not in tokens[0]:
        return {tokens[0]: " ".join(tokens[1:])}
    return dict(t.split("=", 1) for t in tokens)


def expand(value: str, scope: dict[str, str]) -> str:
    return re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: scope.get(m.group(1) or m.group(2), m.group(0)), value)


def copy_parts(args: str) -> tuple[list[str], list[str], str]:
    """(flags, sources, destination) of a COPY/ADD."""
    tokens = json.loads(args) if args.startswith("[") else shlex.split(args)
    flags = [t for t in tokens if t.startswith("--")]
    paths = [t for t in tokens if not t.startswith("--")]
    return flags, paths[:-1], paths[-1]


def run_parts(args: str) -> tuple[list[str], str]:
    """(flags, shell command) of a RUN: BuildKit's leading --mount=..., --network=... flags apart."""
    flags = []
    rest = args
    while m := re.match(r"(--[a-z-]+=\S+)\s+", rest):
        flags.append(m.group(1))
        rest = rest[m.end():]
    return flags, rest


@dataclass
class Stage:
    name: str | None     # FROM ... AS name
    base: str            # what it starts from: an image or an earlier stage's name
    instrs: list[Instr]  # its instructions after FROM
    start: int           # index of its FROM in the parsed list


def stages(df: list[Instr]) -> list[Stage]:
    out: list[Stage] = []
    for n, ins in enumerate(df):
        if ins.cmd == "FROM":
            words = ins.args.split()
            words = [w for w in words if not w.startswith("--")]          # --platform=...
            name = words[2] if len(words) >= 3 and words[1].upper() == "AS" else None
            out.append(Stage(name, words[0], [], n))
        elif out:
            out[-1].instrs.append(ins)
    return out


@pytest.fixture(scope="module")
def df() -> list[Instr]:
    return parse_dockerfile(DOCKERFILE.read_text())


@pytest.fixture(scope="module")
def scope(df) -> dict[str, str]:
    """ARG defaults and ENV values, each as the build ends (later ones win), expanded in order."""
    values: dict[str, str] = {}
    for ins in df:
        if ins.cmd == "ARG":
            name, _, default = ins.args.partition("=")
            values.setdefault(name.strip(), expand(default.strip().strip('"'), values))
        elif ins.cmd == "ENV":
            for k, v in env_pairs(ins.args).items():
                values[k] = expand(v, values)
    return values


def arg_default(df, name: str) -> str:
    found = [i.args.partition("=")[2].strip().strip('"') for i in df
             if i.cmd == "ARG" and i.args.partition("=")[0].strip() == name]
    assert found, f"no ARG {name} in the Dockerfile"
    assert found[0], f"ARG {name} has no default"
    return found[0]


def index(df, pred, what: str) -> int:
    hits = [n for n, i in enumerate(df) if pred(i)]
    assert hits, f"no instruction: {what}"
    return hits[0]


def uses(text: str, var: str) -> bool:
    return f"${{{var}}}" in text or re.search(rf"\${var}\b", text) is not None


def test_parser_joins_continuations_and_skips_comments():
    got = parse_dockerfile("# c\nFROM x\nRUN a \\\n  # inner comment\n  && b \\\n\n  && c\nenv A=1 B=\"x y\"\n")
    assert [(i.cmd, i.args) for i in got] == [("FROM", "x"), ("RUN", "a && b && c"), ("ENV", 'A=1 B="x y"')]
    assert env_pairs(got[2].args) == {"A": "1", "B": "x y"}
    assert copy_parts("--chmod=0755 a b /dst/") == (["--chmod=0755"], ["a", "b"], "/dst/")
    assert run_parts("--mount=type=bind,from=w,source=/d,target=/t pip install /t/x.whl") == \
        (["--mount=type=bind,from=w,source=/d,target=/t"], "pip install /t/x.whl")
    got = stages(parse_dockerfile("ARG I=x\nFROM ${I} AS base\nRUN a\nFROM base AS w\nRUN b\nFROM base\nRUN c\n"))
    assert [(st.name, st.base, [i.args for i in st.instrs]) for st in got] == \
        [("base", "${I}", ["a"]), ("w", "base", ["b"]), (None, "base", ["c"])]


# --------------------------------------------------------------------------- base image, wheels
def test_base_image_and_torch_wheel_variant_are_build_args_that_agree(df):
    froms = [i for i in df if i.cmd == "FROM"]
    i_from = df.index(froms[0])
    assert froms[0].args.split()[0] in ("${CUDA_IMAGE}", "$CUDA_IMAGE"), "FROM must use the CUDA_IMAGE build arg"
    for st in stages(df)[1:]:       # one base image: every later stage starts from an earlier one
        assert st.base in {s.name for s in stages(df) if s.start < st.start}, \
            f"stage '{st.name}' starts from '{st.base}', not from an earlier stage of the CUDA base"
    assert any(i.cmd == "ARG" and i.args.startswith("CUDA_IMAGE=") for i in df[:i_from]), \
        "ARG CUDA_IMAGE must be declared before FROM to be usable there"
    base = arg_default(df, "CUDA_IMAGE")
    m = re.fullmatch(r"nvidia/cuda:(\d+)\.(\d+)(?:\.\d+)?-(base|runtime|cudnn-runtime)-ubuntu\d\d\.\d\d", base)
    assert m, f"CUDA_IMAGE default '{base}' is not an nvidia/cuda runtime-side image (no devel)"

    index_url = arg_default(df, "TORCH_INDEX")
    w = re.fullmatch(r"https://download\.pytorch\.org/whl/cu(\d+)", index_url)
    assert w, f"TORCH_INDEX default '{index_url}' is not a PyTorch CUDA wheel index"
    assert w.group(1) == m.group(1) + m.group(2), f"base image CUDA {m.group(1)}.{m.group(2)} != wheels cu{w.group(1)}"

    torch_runs = [i for i in df if i.cmd == "RUN" and "pip install" in i.args and uses(i.args, "TORCH_INDEX")]
    assert torch_runs, "no `pip install` from ${TORCH_INDEX}"
    assert re.search(r"--(extra-)?index-url[ =]\"?\$\{?TORCH_INDEX", torch_runs[0].args)


def test_torch_is_pinned_within_the_project_cap(df):
    version = Version(arg_default(df, "TORCH_VERSION"))
    assert version <= TORCH_CAP
    torch_req = next(Requirement(r) for r in _pyproject()["project"]["dependencies"]
                     if Requirement(r).name == "torch")
    assert torch_req.specifier.contains(version), f"torch {version} outside pyproject's '{torch_req.specifier}'"
    assert arg_default(df, "TORCHVISION_VERSION")
    run = next(i.args for i in df if i.cmd == "RUN" and uses(i.args, "TORCH_INDEX"))
    assert re.search(r"torch==\$\{?TORCH_VERSION", run) and re.search(r"torchvision==\$\{?TORCHVISION_VERSION", run)
    deps = df[_deps_index(df)].args
    assert " -c " in deps and uses(deps, "TORCH_VERSION"), \
        "the dependency install must hold torch at TORCH_VERSION (a constraints file)"


# --------------------------------------------------------------------------- layers
def _deps_index(df) -> int:
    return index(df, lambda i: i.cmd == "RUN" and "pip install" in i.args and " -r " in i.args
                 and "pyproject" in i.args, "RUN pip install -r <requirements from pyproject.toml>")


def test_dependencies_are_installed_before_the_code_is_copied(df):
    copies = [(n, *copy_parts(i.args)) for n, i in enumerate(df) if i.cmd in ("COPY", "ADD")]
    i_pyproject = next(n for n, _, src, _ in copies if "pyproject.toml" in src)
    i_deps = _deps_index(df)
    i_code = next(n for n, _, src, _ in copies if any(s.rstrip("/") == "kbr" for s in src))
    i_torch = index(df, lambda i: i.cmd == "RUN" and uses(i.args, "TORCH_INDEX"), "torch install")
    assert i_pyproject < i_deps < i_code, "order must be: COPY pyproject.toml, install deps, COPY kbr/"
    assert i_torch < i_code
    early = [s for n, _, src, _ in copies if n < i_deps for s in src]
    assert set(early) <= {"pyproject.toml", "docker/pyproject_deps.py"}, \
        f"only the dependency list may be copied before the dependency install, not {early}"
    assert any(i.cmd == "RUN" and "pip install" in i.args and "--no-deps" in i.args for i in df[i_code:]), \
        "the package itself is installed after the code copy, without dependencies"


def test_the_image_installs_the_built_wheel_not_a_checkout(df):
    runs = [i for i in df if i.cmd == "RUN"]
    for i in runs:
        assert not re.search(r"pip\s+install\b[^&|;]*\s(-e|--editable)\b", i.args), \
            f"line {i.line}: no editable install, the image installs the wheel"
    all_stages = stages(df)
    builders = [st for st in all_stages
                if any(i.cmd == "RUN" and re.search(r"\bpip\s+wheel\b", i.args) for i in st.instrs)]
    assert len(builders) == 1, "one stage builds the wheel (pip wheel)"
    build = builders[0]
    assert build.name and build is not all_stages[-1], "the wheel is built in a stage of its own"
    cmd = next(i.args for i in build.instrs if i.cmd == "RUN" and "pip wheel" in i.args)
    for flag in ("--no-deps", "--no-build-isolation", "--no-index"):
        assert flag in cmd, f"pip wheel {flag}: offline, with the dependency layers' setuptools"
    wheel_dir = re.search(r"(?:-w|--wheel-dir)[ =](\S+)", cmd).group(1)
    copied = {src for i in build.instrs if i.cmd == "COPY" for src in copy_parts(i.args)[1]}
    assert {"pyproject.toml", "README.md", "kbr"} <= copied, f"the build reads pyproject.toml, README.md, kbr/: {copied}"
    assert "conf" not in copied, "conf/ is a link to kbr/conf: COPY would copy the link"
    for extra in ("setup.py", "setup.cfg", "MANIFEST.in"):
        assert not (REPO / extra).exists(), f"the build also reads {extra}: copy it in the wheel stage"
    final = all_stages[-1]
    installs = [i for i in final.instrs if i.cmd == "RUN" and re.search(r"pip\s+install\b[^&]*\.whl", i.args)]
    assert installs, "the image's stage installs the wheel (pip install ... .whl)"
    flags, command = run_parts(installs[0].args)
    mount = next((dict(kv.split("=", 1) for kv in f[len("--mount="):].split(",")) for f in flags
                  if f.startswith("--mount=")), {})
    assert mount.get("from") == build.name and mount.get("source", "").rstrip("/") == wheel_dir.rstrip("/"), \
        f"the wheel comes from stage '{build.name}' ({wheel_dir}), mounted: {mount}"
    assert mount.get("target") and f"{mount['target'].rstrip('/')}/" in command
    assert re.search(r"pip\s+install\s[^&]*--no-deps", command) and "--no-index" in command
    for i in final.instrs:
        if i.cmd in ("COPY", "ADD"):
            srcs = copy_parts(i.args)[1]
            assert not {"kbr", "conf", "kbr/", "conf/"} & set(srcs), \
                f"line {i.line}: the package comes only from the wheel, not a copy of the sources"
    # The entry point sources the installed package's allocator.sh through the link next to it.
    assert re.search(r'ln -s "?\$\{?pkg\}?/allocator\.sh"? /opt/kbr/docker/allocator\.sh', command)
    assert re.search(r"\bkbr-train --cfg job\b", command), "the installed configs compose at build time"


def test_copy_sources_exist(df):
    for ins in df:
        if ins.cmd in ("COPY", "ADD"):
            for src in copy_parts(ins.args)[1]:
                assert (REPO / src).exists(), f"line {ins.line}: COPY source '{src}' missing"


def test_every_run_is_valid_sh(df):
    for ins in df:
        if ins.cmd == "RUN":
            flags, command = run_parts(ins.args)
            assert all(f.startswith(("--mount=", "--network=", "--security=")) for f in flags), flags
            r = subprocess.run(["sh", "-n", "-c", command], capture_output=True, text=True)
            assert r.returncode == 0, f"line {ins.line}: {r.stderr}"


def test_build_args_are_declared_in_every_stage_that_uses_them(df):
    """An ARG's scope ends with its stage: a stage that uses a build arg names it again (ARG X,
    which takes the default declared before the first FROM), or ${X} is empty there."""
    i_first = index(df, lambda i: i.cmd == "FROM", "FROM")
    global_args = {i.args.partition("=")[0].strip() for i in df[:i_first] if i.cmd == "ARG"}
    assert {"CUDA_IMAGE", "TORCH_INDEX", "ALLOCATOR", "KBR_UID"} <= global_args, \
        "the build args and their defaults are declared before the first FROM"
    for i in df[:i_first]:
        assert i.cmd == "ARG", f"line {i.line}: only ARG may come before the first FROM"
    env_of: dict[str, set[str]] = {}
    for st in stages(df):
        declared = {i.args.partition("=")[0].strip() for i in st.instrs if i.cmd == "ARG"}
        env = set(env_of.get(st.base, set()))
        for i in st.instrs:
            if i.cmd == "ENV":
                env |= set(env_pairs(i.args))
            if i.cmd in ("ARG", "ENV"):
                text = i.args.partition("=")[2] if i.cmd == "ARG" else " ".join(env_pairs(i.args).values())
            else:
                text = i.args
            for var in global_args:
                if uses(text, var):
                    assert var in declared or var in env, \
                        f"line {i.line}: stage '{st.name}' uses ${{{var}}} without ARG {var} in the stage"
        env_of[st.name] = env


# --------------------------------------------------------------------------- user, entry point
def test_runs_as_a_non_root_user_created_with_a_home(df, scope):
    i_entry = index(df, lambda i: i.cmd == "ENTRYPOINT", "ENTRYPOINT")
    users = [(n, i) for n, i in enumerate(df) if i.cmd == "USER"]
    assert users and users[-1][0] < i_entry, "USER must come before ENTRYPOINT"
    user = expand(users[-1][1].args, scope).split(":")[0]
    assert user not in ("root", "0", ""), f"runs as '{user}'"
    uid = user if user.isdigit() else None
    creates = [i.args for i in df[:users[-1][0]] if i.cmd == "RUN" and "useradd" in i.args]
    assert creates, "the user is created with useradd"
    made = expand(creates[0], scope)
    assert "--create-home" in made or " -m " in made
    if uid:
        assert re.search(rf"--uid[ =]\"?{uid}\b", made), f"uid {uid} is the user created"
    assert uid == "1000" or "--uid" in made


def test_entrypoint_is_absolute_exec_form_and_copied_executable(df):
    entries = [i for i in df if i.cmd == "ENTRYPOINT"]
    assert len(entries) == 1
    form = json.loads(entries[0].args)      # exec form: a JSON list (shell form is not JSON)
    assert isinstance(form, list) and form and form[0].startswith("/"), "exec form with an absolute path"
    target = form[0]
    copied = [(flags, src) for flags, src, dst in (copy_parts(i.args) for i in df if i.cmd == "COPY")
              if dst == target or (dst.endswith("/") and dst + Path(target).name == target)]
    assert copied, f"no COPY puts the entry point at {target}"
    flags, src = copied[-1]
    assert src == ["docker/entrypoint.sh"]
    assert any(re.fullmatch(r"--chmod=0?7[0-7]5", f) for f in flags) or \
        any(i.cmd == "RUN" and "chmod" in i.args and target in i.args for i in df), "the entry point must be executable"


# --------------------------------------------------------------------------- env, volumes
def _volumes(df) -> list[str]:
    vols: list[str] = []
    for i in df:
        if i.cmd == "VOLUME":
            vols += json.loads(i.args) if i.args.startswith("[") else i.args.split()
    return vols


def test_caches_data_and_runs_live_on_volumes_that_the_docs_mount(df, scope):
    vols = _volumes(df)
    assert {"/data", "/runs", "/cache"} <= set(vols)

    def on_volume(path):
        return any(path == v or path.startswith(v.rstrip("/") + "/") for v in vols)

    for key in ("HF_HOME", "TORCH_HOME", "KBR_DATA_DIR", "KBR_LOG_DIR"):
        assert key in scope, f"ENV {key} missing"
    for key in ("HF_HOME", "TORCH_HOME", "XDG_CACHE_HOME", "TRITON_CACHE_DIR", "KBR_DATA_DIR", "KBR_LOG_DIR",
                "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        if key in scope:
            assert on_volume(scope[key]), f"{key}={scope[key]} is not on a VOLUME {vols}"
    readme = (DOCKER / "README.md").read_text()
    sbatch = SBATCH.read_text()
    for v in ("/data", "/runs", "/cache"):
        assert re.search(rf"-v \S+:{v}\b", readme), f"README shows no `docker run -v ...:{v}`"
        assert f":{v}" in sbatch, f"kbr.sbatch does not bind {v}"


def test_runtime_env_and_allocator_switch(df, scope):
    assert scope.get("PYTHONUNBUFFERED") == "1"
    assert scope.get("PIP_NO_CACHE_DIR", "").lower() in ("1", "true", "yes", "on", "off", "0")
    allocator = arg_default(df, "ALLOCATOR")
    assert allocator in ("tcmalloc", "jemalloc", "glibc")
    raw_env = {k: v for i in df if i.cmd == "ENV" for k, v in env_pairs(i.args).items()}
    assert uses(raw_env.get("KBR_ALLOCATOR", ""), "ALLOCATOR"), "ENV KBR_ALLOCATOR must carry the ALLOCATOR arg"
    assert "LD_PRELOAD" not in raw_env, "the preload is the entry point's job (switchable at run time)"
    runs = " ".join(i.args for i in df if i.cmd == "RUN")
    for pkg in ("libtcmalloc-minimal4", "libjemalloc2"):
        run = next((i.args for i in df if i.cmd == "RUN" and pkg in i.args), "")
        assert uses(run, "ALLOCATOR"), f"{pkg} is installed depending on the ALLOCATOR arg"
    assert not re.search(r"\blibgl", runs, re.I), "OpenCV is the headless build: no libGL"
    deps = [Requirement(r).name for r in _pyproject()["project"]["dependencies"]]
    assert "opencv-python-headless" in deps and "opencv-python" not in deps


# --------------------------------------------------------------------------- the entry point script
def test_entrypoint_script_is_posix_sh_and_executable():
    text = ENTRYPOINT.read_text()
    assert text.startswith("#!/bin/sh\n")
    for shell in ("sh", "dash"):
        if shutil.which(shell):
            r = subprocess.run([shell, "-n", str(ENTRYPOINT)], capture_output=True, text=True)
            assert r.returncode == 0, r.stderr
    code = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    for bashism in (r"\[\[", r"\bfunction\s", r"\bsource\s", r"\$'", r"\blocal\s", r"<<<", r"\$\{\w+//"):
        assert not re.search(bashism, code), f"not POSIX sh: {bashism}"
    assert re.search(r"^\s*exec python ", code, re.M), "python must replace the shell (exec)"
    mode = ENTRYPOINT.stat().st_mode
    assert mode & stat.S_IXUSR and os.access(ENTRYPOINT, os.X_OK), "docker/entrypoint.sh must be executable"
    if shutil.which("git"):
        r = subprocess.run(["git", "ls-files", "-s", "--", "docker/entrypoint.sh"], cwd=REPO,
                           capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip():
            assert r.stdout.split()[0] == "100755", "commit docker/entrypoint.sh with mode 100755 (git add --chmod=+x)"


@pytest.fixture
def sandbox(tmp_path):
    """A PATH with a stand-in `python` (prints LD_PRELOAD and its argv) and a stand-in command."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    report = '#!/bin/sh\nprintf "WHO=%s\\n" "{who}"\nprintf "PRELOAD=%s\\n" "${{LD_PRELOAD-<unset>}}"\n' \
             'for a in "$@"; do printf "ARG=%s\\n" "$a"; done\n'
    for name in ("python", "kbr-fake"):
        (bin_dir / name).write_text(report.format(who=name))
        (bin_dir / name).chmod(0o755)
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text(report.format(who="venv-python"))
    (venv / "bin" / "python").chmod(0o755)
    lib = tmp_path / "libjemalloc.so.2"
    lib.write_bytes(b"")                       # only its existence matters to the entry point
    (tmp_path / "libtcmalloc_minimal.so.4").write_bytes(b"")

    def run(*args, _entry=ENTRYPOINT, **env):
        base = {"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(tmp_path), "LANG": "C"}
        base.update({k: str(v) for k, v in env.items() if v is not None})
        r = subprocess.run([str(_entry), *args], env=base, capture_output=True, text=True, timeout=10)
        lines = r.stdout.splitlines()
        who = next((ln[4:] for ln in lines if ln.startswith("WHO=")), None)
        preload = next((ln[8:] for ln in lines if ln.startswith("PRELOAD=")), None)
        argv = [ln[4:] for ln in lines if ln.startswith("ARG=")]
        return r.returncode, who, preload, argv, r.stderr

    run.lib, run.venv, run.tmp = lib, venv, tmp_path
    return run


def test_entrypoint_passes_every_argument_to_train_py(sandbox):
    args = ["+experiment=ablate_araug", "preset=paper", "seed=42", "hydra.run.dir=/runs/a b", "x=$HOME", "-m"]
    rc, who, preload, argv, _ = sandbox(*args, KBR_ALLOCATOR="glibc")
    assert rc == 0 and who == "python"
    assert Path(argv[0]).resolve() == (REPO / "train.py").resolve(), "absolute train.py next to docker/"
    assert argv[1:] == args
    assert preload == "<unset>"
    rc, who, _, argv, _ = sandbox()                       # no args, no KBR_ALLOCATOR: plain train.py
    assert rc == 0 and who == "python" and len(argv) == 1 and argv[0].endswith("train.py")


def test_entrypoint_in_the_image_layout_sources_the_installed_allocator(sandbox):
    """As docker/Dockerfile lays it out: /opt/kbr holds train.py and docker/, no kbr/ (the package is
    in site-packages, from the wheel), and docker/allocator.sh links to the installed package's file."""
    opt = sandbox.tmp / "opt" / "kbr"
    pkg = sandbox.tmp / "venv" / "lib" / "python3" / "site-packages" / "kbr"
    (opt / "docker").mkdir(parents=True)
    pkg.mkdir(parents=True)
    shutil.copy2(REPO / "kbr" / "allocator.sh", pkg / "allocator.sh")
    entry = opt / "docker" / "entrypoint.sh"
    shutil.copy2(ENTRYPOINT, entry)
    entry.chmod(0o755)
    (opt / "train.py").write_text("")
    (opt / "docker" / "allocator.sh").symlink_to(pkg / "allocator.sh")
    lib = str(sandbox.lib)
    rc, who, preload, argv, err = sandbox("seed=1", _entry=entry, KBR_ALLOCATOR="jemalloc", KBR_ALLOCATOR_LIB=lib)
    assert (rc, who, preload) == (0, "python", lib), err
    assert argv == [str(opt / "train.py"), "seed=1"]
    rc, who, _, _, err = sandbox("seed=1", _entry=entry, KBR_ALLOCATOR="tcmallocc")
    assert rc != 0 and who is None and "KBR_ALLOCATOR" in err, "the installed allocator.sh ran"
    (opt / "docker" / "allocator.sh").unlink()
    rc, who, _, _, err = sandbox("seed=1", _entry=entry)
    assert rc == 2 and who is None and "allocator.sh" in err, "no allocator.sh: a clear error, nothing started"


def test_entrypoint_runs_a_command_given_first(sandbox):
    rc, who, _, argv, _ = sandbox("kbr-fake", "ckpt=/runs/x.ckpt", "eval=syns_val")
    assert (rc, who, argv) == (0, "kbr-fake", ["ckpt=/runs/x.ckpt", "eval=syns_val"])
    rc, who, _, argv, _ = sandbox("no-such-command", "seed=1")        # not a command: a Hydra argument
    assert who == "python" and argv[1:] == ["no-such-command", "seed=1"]


def test_entrypoint_preloads_jemalloc_only_when_asked_and_present(sandbox):
    lib = str(sandbox.lib)
    rc, _, preload, _, _ = sandbox("seed=1", KBR_ALLOCATOR="jemalloc", KBR_ALLOCATOR_LIB=lib)
    assert rc == 0 and preload == lib
    rc, _, preload, _, _ = sandbox("seed=1", KBR_ALLOCATOR="jemalloc", KBR_ALLOCATOR_LIB=lib, LD_PRELOAD="/x/other.so")
    assert preload == f"{lib}:/x/other.so", "an existing preload is kept"
    rc, _, preload, _, err = sandbox("seed=1", KBR_ALLOCATOR="jemalloc", KBR_ALLOCATOR_LIB=sandbox.tmp / "missing.so")
    assert rc == 0 and preload == "<unset>" and "jemalloc" in err, "absent library: warn, glibc malloc"
    rc, _, preload, _, _ = sandbox("seed=1", KBR_ALLOCATOR="glibc", KBR_ALLOCATOR_LIB=lib)
    assert rc == 0 and preload == "<unset>"
    tc = str(sandbox.tmp / "libtcmalloc_minimal.so.4")
    rc, _, preload, _, _ = sandbox("seed=1", KBR_ALLOCATOR="tcmalloc", KBR_ALLOCATOR_LIB=tc, LD_PRELOAD=tc)
    assert rc == 0 and preload == tc, "a library already preloaded is not added twice"
    rc, who, _, _, err = sandbox("seed=1", KBR_ALLOCATOR="tcmallocc")
    assert rc != 0 and who is None and "KBR_ALLOCATOR" in err, "a typo fails before training starts"


def test_entrypoint_prefers_the_image_venv_and_warns_on_unwritable_cache(sandbox):
    rc, who, _, _, _ = sandbox("seed=1", KBR_VENV=sandbox.venv)
    assert rc == 0 and who == "venv-python"
    blocker = sandbox.tmp / "a_file"
    blocker.write_text("")
    rc, who, _, _, err = sandbox("seed=1", HF_HOME=blocker / "hf", TORCH_HOME=sandbox.tmp / "torch")
    assert rc == 0 and who == "python" and "/cache" in err and str(blocker / "hf") in err
    assert (sandbox.tmp / "torch").is_dir(), "a writable cache folder is created"


# --------------------------------------------------------------------------- helpers shipped in docker/
def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, DOCKER / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pyproject() -> dict:
    try:
        import tomllib
    except ImportError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_pyproject_deps_lists_dependencies_extras_and_build_requirements():
    deps = _load("pyproject_deps")
    meta = _pyproject()
    got = deps.requirements(str(REPO / "pyproject.toml"), "slowtv")
    want = meta["project"]["dependencies"] + meta["project"]["optional-dependencies"]["slowtv"] \
        + meta["build-system"]["requires"]
    assert set(got) == set(want) and len(got) == len(set(got))
    assert deps.requirements(str(REPO / "pyproject.toml"), "")[: len(meta["project"]["dependencies"])] == \
        meta["project"]["dependencies"]
    with pytest.raises(SystemExit):
        deps.requirements(str(REPO / "pyproject.toml"), "nope")


def test_the_image_installs_the_shard_readers_by_default(df):
    """A cluster image trains from shards behind a URL: LitData and fsspec's s3/gs backends are in the
    default EXTRAS' requirements."""
    deps = _load("pyproject_deps")
    extras = arg_default(df, "EXTRAS")
    names = {Requirement(r).name for r in deps.requirements(str(REPO / "pyproject.toml"), extras)}
    assert "shards" in extras.split(",") and {"litdata", "fsspec", "s3fs", "gcsfs"} <= names


def test_prefetch_lists_the_pretrained_encoders_of_a_model_config():
    prefetch = _load("prefetch_weights")
    cfg = yaml.safe_load((REPO / "conf/model/kbr.yaml").read_text())
    want = [cfg[k]["encoder"] for k in ("depth_net", "pose_net") if cfg[k].get("pretrained")]
    got = prefetch.pretrained_encoders(REPO / "conf/model/kbr.yaml")
    assert got == want and got, "the paper config's pretrained encoders, names as written (tags included)"
    assert prefetch.pretrained_encoders(REPO / "conf/model/small.yaml") == []


# --------------------------------------------------------------------------- SLURM script
def test_sbatch_script_requests_one_gpu_and_runs_the_image_with_nv():
    text = SBATCH.read_text()
    directives = re.findall(r"^#SBATCH\s+(\S+)", text, re.M)
    assert directives, "no #SBATCH lines"
    assert "--nodes=1" in directives
    assert any(re.fullmatch(r"--(gpus(-per-node)?=1|gres=gpu:1)", d) for d in directives)
    code = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    call = re.search(r"apptainer\s+(run|exec)\b(.*)", code, re.S)
    assert call and "--nv" in call.group(2).split("\n\n")[0], "apptainer must get --nv"
    assert re.search(r"\bsrun\b[^\n]*\bapptainer\s", code), "srun launches the container (a job step)"
    assert "WANDB_MODE" in code and "offline" in code
    if shutil.which("bash"):
        r = subprocess.run(["bash", "-n", str(SBATCH)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


# --------------------------------------------------------------------------- build context filter
def _ignore_rules() -> list[tuple[bool, re.Pattern]]:
    rules = []
    for ln in IGNORE.read_text().splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        keep = ln.startswith("!")
        pat = ln[1:] if keep else ln
        rx, i, pat = "", 0, pat.strip("/")
        while i < len(pat):
            if pat.startswith("**/", i):
                rx, i = rx + "(?:.*/)?", i + 3
            elif pat.startswith("**", i):
                rx, i = rx + ".*", i + 2
            elif pat[i] == "*":
                rx, i = rx + "[^/]*", i + 1
            elif pat[i] == "?":
                rx, i = rx + "[^/]", i + 1
            else:
                rx, i = rx + re.escape(pat[i]), i + 1
        rules.append((keep, re.compile(rx)))
    return rules


def ignored(path: str, rules) -> bool:
    """Docker's rule: a pattern excludes a path if it matches the path or one of its parent folders;
    the last matching line wins, `!` re-includes."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    verdict = False
    for keep, rx in rules:
        if any(rx.fullmatch(p) for p in prefixes):
            verdict = not keep
    return verdict


def test_dockerignore_excludes_data_runs_and_checkpoints_but_not_what_is_copied(df):
    rules = _ignore_rules()
    for path in ("data/synthetic_v4/train/0.png", "outputs/runs/x/checkpoints/last.ckpt", "multirun/a/b",
                 "wandb/run-1/files", "last.ckpt", "some/deep/epoch=3.ckpt", ".git/HEAD",
                 "kbr/__pycache__/geometry.cpython-311.pyc", "kbr.egg-info/PKG-INFO"):
        assert ignored(path, rules), f"'{path}' would be sent to the build"
    for ins in df:
        if ins.cmd != "COPY":
            continue
        for src in copy_parts(ins.args)[1]:
            root = REPO / src
            files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()
                                                   and "__pycache__" not in p.parts]
            for f in files:
                rel = f.relative_to(REPO).as_posix()
                assert not ignored(rel, rules), f"'{rel}' is copied by line {ins.line} but excluded from the context"
    assert not ignored("kbr/data/splits", rules), "only the top-level data/ is excluded"


def test_sbatch_script_builds_the_apptainer_command(tmp_path):
    """Run as a plain bash script with a stand-in `srun` that prints its argv and environment."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text('#!/bin/sh\nfor a in "$@"; do printf "ARG=%s\\n" "$a"; done\n'
                                  'printf "WANDB_MODE=%s\\nHF_HUB_OFFLINE=%s\\n" "$WANDB_MODE" "$HF_HUB_OFFLINE"\n')
    (bin_dir / "srun").chmod(0o755)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(tmp_path), "KBR_SIF": "/img/kbr.sif",
           "KBR_DATA": str(tmp_path / "d"), "KBR_RUNS": str(tmp_path / "r"), "KBR_CACHE": str(tmp_path / "c")}

    def run(*args, **extra):
        r = subprocess.run(["bash", str(SBATCH), *args], env={**env, **extra}, capture_output=True, text=True,
                           timeout=10)
        assert r.returncode == 0, r.stderr
        return [ln[4:] for ln in r.stdout.splitlines() if ln.startswith("ARG=")], r.stdout

    argv, out = run("+experiment=ablate_araug", "preset=paper", "seed=42")
    i = argv.index("apptainer")
    assert argv[i + 1] == "run" and "--nv" in argv[i:]
    assert f"{tmp_path}/d:/data,{tmp_path}/r:/runs,{tmp_path}/c:/cache" in argv
    assert argv[-6:-1] == ["/img/kbr.sif", "+experiment=ablate_araug", "preset=paper", "seed=42",
                           "slurm_requeue=scontrol"]
    run_dir = argv[-1]
    assert re.fullmatch(r"hydra\.run\.dir=/runs/sbatch/kbr-[0-9a-f]{10}", run_dir), run_dir
    assert "WANDB_MODE=offline" in out and "HF_HUB_OFFLINE=1" in out
    assert (tmp_path / "r").is_dir() and (tmp_path / "c").is_dir()
    # A requeue or resubmission of the same overrides lands in the same run folder (and resumes).
    assert run("+experiment=ablate_araug", "preset=paper", "seed=42", SLURM_JOB_ID="99")[0][-1] == run_dir
    assert run("+experiment=ablate_araug", "preset=paper", "seed=195")[0][-1] != run_dir
    assert run("seed=1", KBR_RUN_NAME="mine")[0][-1] == "hydra.run.dir=/runs/sbatch/mine"
    argv, out = run(WANDB_MODE="online")
    assert argv[-3] == "preset=paper" and "WANDB_MODE=online" in out, "no arguments: the paper run"
    # Without a container: the given Python runs kbr's training CLI, the run folder under KBR_RUNS.
    argv, _ = run("seed=3", KBR_PYTHON="/venv/bin/python")
    assert "apptainer" not in argv and argv[argv.index("/venv/bin/python"):][:3] == ["/venv/bin/python", "-m",
                                                                                     "kbr.cli.train"]
    assert argv[-1].startswith(f"hydra.run.dir={tmp_path}/r/sbatch/kbr-")
