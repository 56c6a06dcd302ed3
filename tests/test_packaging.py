"""The package as a user installs it (issue 9): what the code reads ships inside the wheel, the
wheel puts nothing but `mg_env` at the top level, and a non-editable install works outside the repo."""
import os
import re
import subprocess
import sys
import zipfile
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = ("mg_env", "dataset_tools")  # installed code: must not climb out of the package
SCRIPT_DIRS = ("bench", "examples")  # run from a checkout (agents/: its owners' tests, being written)


def _py_files(dirs=PACKAGE_DIRS):
    return [p for d in dirs for p in (ROOT / d).rglob("*.py")]


def test_run_time_data_is_package_data_found_without_the_checkout():
    import tomllib

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["mg_env"]
    shipped = sorted((ROOT / "mg_env" / "assets").rglob("*.json"))
    assert {p.parent.name for p in shipped} >= {"contact_candidates", "phrasings"}
    for p in shipped:
        rel = p.relative_to(ROOT / "mg_env").as_posix()
        assert any(fnmatch(rel, pat) for pat in patterns), rel
    # data is located through importlib.resources, never by climbing out of the package
    offenders = [str(p.relative_to(ROOT)) for p in _py_files() if re.search(r"parents\[[1-9]\]", p.read_text())]
    assert offenders == [], offenders


def test_comments_cite_sources_in_the_repo_or_papers():
    missing_doc = "RESEARCH" + ".md"  # a notes file of the build machine, not part of the repository
    assert not (ROOT / missing_doc).exists()
    offenders = [str(p.relative_to(ROOT)) for p in _py_files(PACKAGE_DIRS + SCRIPT_DIRS) if missing_doc in p.read_text()]
    assert offenders == [], offenders


def test_one_name_per_process():
    code = ("import sys, types; sys.modules['mg_env.dataset_tools'] = types.ModuleType('mg_env.dataset_tools');"
            "import dataset_tools")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0 and "imported while mg_env.dataset_tools is already loaded" in r.stderr


CHECK = r'''
import json, os, sys
from pathlib import Path
# a clean machine: forget the developer's editable install that --system-site-packages lets in
sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
import mg_env
assert Path(mg_env.__file__).is_relative_to(sys.prefix), mg_env.__file__
for name in ("agents", "dataset_tools"):
    try:
        __import__(name)
        raise SystemExit(f"top-level {name} is installed")
    except ImportError:
        pass
from mg_env.agents.base import Agent, make_agent  # noqa: F401
import mg_env.agents.evaluate, mg_env.agents.samples, mg_env.agents.retrieval  # noqa: E401,F401  (they use dataset_tools)
from mg_env.dataset_tools.build import main
from mg_env.dataset_tools.synth.contacts import load_candidates
from mg_env.dataset_tools.synth.dataset import load_dataset
print("candidates", {h: len(load_candidates(h)) for h in ("allegro", "shadow", "panda")})
out = Path("ds")
assert main(["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "1", "--out", str(out)]) == 0
ds = load_dataset(out)
print("grasps", len(ds.grasps), "conversations", len(ds.conversations))
assert len(ds.grasps) == 1 and len(ds.conversations) >= 5
from mg_env.agents.samples import load_samples
assert load_samples(out, split="all"), "no evaluation samples from the wheel's dataset tools"
'''


@pytest.mark.slow
def test_wheel_installs_and_works_outside_the_repo(tmp_path):
    src, dist, venv, work = (tmp_path / d for d in ("src", "dist", "venv", "work"))
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for f in files:  # the checkout as committed + new files, without caches or build outputs
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((ROOT / f).read_bytes())
    pip = ["-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run([sys.executable, *pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)],
                   check=True, capture_output=True)
    wheel, = dist.glob("mg_env-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"mg_env", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1]
                                                + ".dist-info"}
    for must in ("mg_env/assets/phrasings/en.json", "mg_env/assets/contact_candidates/allegro.json",
                 "mg_env/dataset_tools/synth/conversations.py", "mg_env/agents/base.py"):
        assert must in names, must
    # torch, sapien, ... come from this interpreter's site-packages: nothing is downloaded
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    subprocess.run([py, *pip, "install", "--no-deps", "--no-build-isolation", str(wheel)], check=True,
                   capture_output=True)
    work.mkdir()
    env = {**os.environ, "MG_ENV_CACHE": str(tmp_path / "cache"), "MG_ENV_LIBRARY": str(tmp_path / "lib"),
           "PYTHONPATH": ""}
    r = subprocess.run([py, "-c", CHECK], cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert "grasps 1" in r.stdout
    # an editable install of the checkout maps the same folders (mg_env.dataset_tools -> dataset_tools/);
    # the top-level name as well in one process is refused, not silently duplicated
    # (Python < 3.12 puts an old setuptools into every venv, without bdist_wheel: use this interpreter's)
    subprocess.run([py, *pip, "uninstall", "-y", "setuptools"], check=True, capture_output=True)
    subprocess.run([py, *pip, "install", "--no-deps", "--no-build-isolation", "-e", str(src)], check=True,
                   capture_output=True)
    twin = (f"import mg_env.dataset_tools.build as b; assert b.__file__.startswith({str(src)!r}), b.__file__; "
            f"import sys; sys.path.insert(0, {str(src)!r}); import dataset_tools")
    r = subprocess.run([py, "-c", twin], cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode != 0 and "imported while mg_env.dataset_tools is already loaded" in r.stderr, r.stderr
