"""The wheel, built and installed as a user (or the Docker image) gets it: not the editable checkout.

Built once per module (offline: ``pip wheel --no-deps --no-build-isolation --no-index``), installed
with ``pip install --no-deps --target <tmp>/site``, and run from a folder outside the repository
with ``PYTHONPATH=<tmp>/site``: the kbr-* commands must find their configs, split files and
reference results in the installed package, and the demo must train end to end (``KBR_SMOKE=1``).

Isolation from the editable install. ``PYTHONPATH`` does win for ``import kbr`` itself, but the
editable install's ``__editable__.kbr-*.pth`` puts setuptools' ``_EditableFinder`` on ``sys.meta_path``
of every interpreter that processes the system site-packages, and that finder answers for any
immediate submodule ``kbr.X`` the installed copy lacks: a module left out of the wheel would be
served silently from the source tree. (A ``venv --system-site-packages`` processes those ``.pth``
files too; ``python -I``/``-S`` can't be passed to the console scripts.) So the commands run on the
Python of a bare venv (no system site-packages, no pip) whose one ``.pth`` file names the
folders of the test interpreter's ``sys.path``, less the checkout's own: the dependencies are
importable as they are here, but a ``.pth`` line that is a path only adds that folder, it does
not process the ``.pth`` files in it, so no editable finder is ever installed. pip, run on that
venv's Python, writes console scripts whose shebang is that Python.

The sources are copied (pyproject.toml, README.md, kbr/: everything the build reads) to a temporary
folder first, like docker/Dockerfile's build stage: an in-tree build would write build/ and
kbr.egg-info/ into the checkout, and files left in a stale build/lib get into the wheel.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.xdist_group("test_wheel")   # one worker: the wheel is built and installed once

REPO = Path(__file__).resolve().parent.parent
PKG = REPO / "kbr"
DATA_DIRS = ("conf", "data/splits", "reference")      # package data, every file of them
BUILD_INPUTS = ("pyproject.toml", "README.md")        # with kbr/: all that the build reads
PIP_QUIET = ["--disable-pip-version-check", "--no-index", "-q"]


def _no_offline_build() -> str | None:
    """Why an offline build without isolation can't work in this environment (else None)."""
    try:
        import setuptools
        from packaging.version import Version
    except ImportError:
        return "setuptools is not installed (the offline build runs without build isolation)"
    if Version(setuptools.__version__) < Version("64"):
        return f"setuptools {setuptools.__version__} < 64 (pyproject.toml's build requirement)"
    try:
        import setuptools.command.bdist_wheel  # noqa: F401  (setuptools >= 70.1)
    except ImportError:
        try:
            import wheel  # noqa: F401
        except ImportError:
            return "no bdist_wheel: neither setuptools >= 70.1 nor the wheel package"
    return None


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _source_entry(entry: str) -> bool:
    """A sys.path entry of the checkout (the repository, tests/, ...), not of an environment: a venv
    inside the repository (.venv/lib/.../site-packages) holds dependencies and stays."""
    p = Path(entry)
    if (p / "kbr").resolve() == PKG.resolve():
        return True
    return _inside(p, REPO) and not {"site-packages", "dist-packages"} & set(p.parts)


def _files(root: Path) -> set[str]:
    """Files under root as package paths (kbr/...), without byte code."""
    return {p.relative_to(REPO).as_posix() for p in root.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}


@dataclass
class Install:
    root: Path        # the temporary folder of it all
    wheel: Path
    site: Path        # pip install --target
    python: Path      # the bare venv's interpreter
    env: dict
    timings: dict
    smoke: subprocess.Popen | None = None
    smoke_cwd: Path | None = None
    smoke_t0: float = 0.0
    site_before: set | None = None

    def run(self, *args: str, cwd: Path, timeout: float = 120, **extra: str) -> subprocess.CompletedProcess:
        t0 = time.perf_counter()
        r = subprocess.run(list(args), cwd=cwd, env={**self.env, **extra}, capture_output=True, text=True,
                           timeout=timeout)
        self.timings[" ".join(args)[:60]] = round(time.perf_counter() - t0, 1)
        return r

    def cwd(self, name: str) -> Path:
        d = self.root / "cwd" / name
        d.mkdir(parents=True)
        assert not _inside(d, REPO), f"{d} must be outside the repository"
        return d

    def start_smoke(self) -> None:
        """``KBR_SMOKE=1 kbr-train`` in the background: the longest check overlaps the short ones."""
        if self.smoke is not None:
            return
        self.smoke_cwd = self.cwd("smoke")
        self.site_before = _files_under(self.site)
        self.smoke_t0 = time.perf_counter()
        with open(self.root / "smoke.log", "w") as log:
            self.smoke = subprocess.Popen(["kbr-train"], cwd=self.smoke_cwd, env={**self.env, "KBR_SMOKE": "1"},
                                          stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def wait_smoke(self, timeout: float = 600) -> tuple[int, str]:
        self.start_smoke()
        try:
            rc = self.smoke.wait(timeout=timeout)
        finally:
            self.stop_smoke()
        self.timings["KBR_SMOKE=1 kbr-train (background)"] = round(time.perf_counter() - self.smoke_t0, 1)
        return rc, (self.root / "smoke.log").read_text(errors="replace")

    def stop_smoke(self) -> None:
        if self.smoke is not None and self.smoke.poll() is None:
            os.killpg(self.smoke.pid, signal.SIGTERM)     # its own session: the run and its workers
            try:
                self.smoke.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.smoke.pid, signal.SIGKILL)
                self.smoke.wait()


def _check(r: subprocess.CompletedProcess, what: str) -> str:
    assert r.returncode == 0, f"{what} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return r.stdout


@pytest.fixture(scope="module")
def install(tmp_path_factory, request) -> Install:
    if why := _no_offline_build():
        pytest.skip(f"cannot build the wheel offline: {why}")
    for extra in ("setup.py", "setup.cfg", "MANIFEST.in"):
        assert not (REPO / extra).exists(), f"the build reads {extra}: copy it with {BUILD_INPUTS}"
    root = tmp_path_factory.mktemp("wheel")
    assert not _inside(root, REPO), "the temporary folder must be outside the repository"
    timings: dict = {}
    offline = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "PYTHON"))}
    offline.update(PIP_NO_INDEX="1", PIP_ROOT_USER_ACTION="ignore")

    t0 = time.perf_counter()
    src = root / "src"
    src.mkdir()
    for name in BUILD_INPUTS:
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(PKG, src / "kbr", ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
    dist = root / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", *PIP_QUIET, "--no-deps", "--no-build-isolation",
                        "-w", str(dist), str(src)], env=offline, capture_output=True, text=True, timeout=300)
    _check(r, "pip wheel")
    wheels = list(dist.glob("kbr-*.whl"))
    assert len(wheels) == 1, wheels
    timings["build wheel"] = round(time.perf_counter() - t0, 1)

    t0 = time.perf_counter()
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    deps = [p for p in dict.fromkeys(sys.path) if p and Path(p).is_dir() and not _source_entry(p)]
    Path(purelib, "_kbr_test_deps.pth").write_text("".join(f"{p}\n" for p in deps))
    site = root / "site"
    r = subprocess.run([str(python), "-m", "pip", "install", *PIP_QUIET, "--no-deps", "--target", str(site),
                        str(wheels[0])], env=offline, capture_output=True, text=True, timeout=300)
    _check(r, "pip install --target")
    timings["venv + install"] = round(time.perf_counter() - t0, 1)

    env = {k: v for k, v in os.environ.items() if not k.startswith(("KBR_", "PYTHON", "WANDB_", "HYDRA_"))}
    env.update(PYTHONPATH=str(site), PATH=os.pathsep.join([str(site / "bin"), str(venv / "bin"), os.environ["PATH"]]),
               WANDB_MODE="disabled", HYDRA_FULL_ERROR="1")
    inst = Install(root, wheels[0], site, python, env, timings)
    if any(item.name == test_smoke_training_runs_end_to_end_from_the_wheel.__name__ for item in request.session.items):
        inst.start_smoke()
    yield inst
    inst.stop_smoke()
    print("\ntest_wheel timings (s):", json.dumps(timings, indent=1))


# --------------------------------------------------------------------------- the wheel's contents
def test_wheel_carries_every_module_and_all_package_data(install):
    names = set(zipfile.ZipFile(install.wheel).namelist())
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not re.fullmatch(r"kbr-[^/]+\.dist-info", t)} == {"kbr"} and len(tops) == 2, \
        f"the wheel holds the kbr package and its metadata only, not {sorted(tops)}"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    for folder in DATA_DIRS:
        want = _files(PKG / folder)
        assert want, f"kbr/{folder} is empty in the source tree"
        missing = sorted(want - names)
        assert not missing, f"kbr/{folder}: {len(missing)} files not in the wheel " \
                            f"(pyproject.toml [tool.setuptools.package-data]): {missing[:10]}"
    assert "kbr/allocator.sh" in names
    modules = {f for f in _files(PKG) if f.endswith(".py")}
    missing = sorted(modules - names)
    assert not missing, f"modules not in the wheel (a package folder without __init__.py?): {missing[:10]}"
    assert "kbr/conf/train.yaml" in names and "kbr/conf/smoke/synthetic.yaml" in names


def test_installed_copy_is_the_one_imported(install):
    script = install.site / "bin" / "kbr-train"
    assert script.is_file()
    assert str(install.python) in "\n".join(script.read_text().splitlines()[:3]), "console scripts run the bare venv"
    assert shutil.which("kbr-train", path=install.env["PATH"]) == str(script)
    code = ("import json, sys, kbr, kbr.config as c; "
            "print(json.dumps({'kbr': kbr.__file__, 'conf': str(c.CONFIG_DIR), "
            "'finders': [repr(f) for f in sys.meta_path] + [repr(h) for h in sys.path_hooks], "
            "'path': sys.path}))")
    cwd = install.cwd("import")
    got = json.loads(_check(install.run(str(install.python), "-c", code, cwd=cwd), "import kbr").splitlines()[-1])
    assert Path(got["kbr"]).resolve() == (install.site / "kbr" / "__init__.py").resolve()
    assert Path(got["conf"]).resolve() == (install.site / "kbr" / "conf").resolve()
    assert not [f for f in got["finders"] if "editable" in f.lower()], \
        f"the editable install's finder is active and could serve modules from the source tree: {got['finders']}"
    assert not [p for p in got["path"] if p and (Path(cwd, p) / "kbr").resolve() == PKG.resolve()], \
        "the source tree is on sys.path"


# --------------------------------------------------------------------------- the commands
def test_train_composes_the_installed_configs(install):
    cwd = install.cwd("cfg_job")
    # --resolve as well: the paths must default to the working directory (no KBR_DATA_DIR/KBR_LOG_DIR).
    cfg = yaml.safe_load(_check(install.run("kbr-train", "--cfg", "job", "--resolve", cwd=cwd), "kbr-train --cfg job"))
    assert cfg["variant"] == "base" and cfg["seed"] == 42 and cfg["data"]["name"] == "synthetic"
    assert Path(cfg["paths"]["data_dir"]) == cwd.resolve() / "data"
    assert Path(cfg["paths"]["log_dir"]) == cwd.resolve() / "outputs"


def test_train_composes_an_experiment_at_paper_scale(install):
    cwd = install.cwd("cfg_paper")
    out = _check(install.run("kbr-train", "+experiment=ablate_araug", "preset=paper", "--cfg", "job", cwd=cwd),
                 "kbr-train +experiment=ablate_araug preset=paper --cfg job")
    cfg = yaml.safe_load(out)
    assert cfg["variant"] == "no_ar_aug" and cfg["method"]["ar_aug"] is False
    for net in ("depth_net", "pose_net"):
        assert cfg["model"][net]["encoder"].startswith("convnext"), cfg["model"][net]


@pytest.mark.parametrize("command", ["kbr-eval", "kbr-eval-arrays", "kbr-aggregate", "kbr-predict", "kbr-report"])
def test_commands_print_their_help(install, command):
    r = install.run(command, "--help", cwd=install.cwd(command))
    out = _check(r, f"{command} --help")
    assert out.strip() and "usage:" in out.lower(), out


def test_smoke_training_runs_end_to_end_from_the_wheel(install):
    """``KBR_SMOKE=1 kbr-train``, started by the fixture while the tests above run."""
    rc, log = install.wait_smoke()
    assert rc == 0, f"KBR_SMOKE=1 kbr-train failed ({rc}):\n{log[-6000:]}"
    cwd = install.smoke_cwd
    rendered = list((cwd / "data").rglob("*.png"))
    assert rendered, f"no synthetic frames rendered under {cwd / 'data'}"
    runs = sorted((cwd / "outputs" / "runs").glob("*/base/042"))
    assert len(runs) == 1, f"one run folder outputs/runs/<date>/base/042 expected: {runs}"
    results = yaml.safe_load((runs[0] / "results" / "synthetic_last_lsqr.yaml").read_text())
    assert "AbsRel" in results and results["AbsRel"] == results["AbsRel"]   # not NaN
    ckpt = runs[0] / "checkpoints" / "last.ckpt"
    assert ckpt.is_file() and ckpt.stat().st_size > 0
    written = sorted(_files_under(install.site) - install.site_before)
    assert not written, f"a run wrote into the installed package (read-only in the image): {written[:10]}"


def _files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}
