"""The package as a user installs it: what the code reads ships inside the wheel (pinned geometry, the
datasets, the default checkpoints: a ~39 MB wheel), each folder is
imported by one name (`mg_env`, `agents`, `dataset_tools`) in a checkout and from the wheel, and a
non-editable install works outside the repo, from a virtualenv as well as from the system interpreter."""
import os
import re
import subprocess
import sys
import zipfile
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = ("mg_env", "agents", "dataset_tools")  # installed code: must not climb out of the package
SCRIPT_DIRS = ("bench", "examples")  # run from a checkout


def _py_files(dirs=PACKAGE_DIRS):
    return [p for d in dirs for p in (ROOT / d).rglob("*.py")]


def test_run_time_data_is_shipped_and_found_by_one_function():
    from mg_env.paths import asset_path

    shipped = sorted((ROOT / "assets").rglob("*.json"))
    assert {p.parent.name for p in shipped} >= {"contact_candidates", "phrasings"}
    assert asset_path("phrasings", "en.json").is_file()
    # data is located through mg_env.paths, never by climbing out of the package
    offenders = [str(p.relative_to(ROOT)) for p in _py_files() if re.search(r"parents\[[1-9]\]", p.read_text())]
    assert offenders == [], offenders


def test_one_import_name_per_folder():
    """No module imports the project's folders by a second name, and no import is tried two ways."""
    offenders = [str(p.relative_to(ROOT)) for p in _py_files(PACKAGE_DIRS + SCRIPT_DIRS + ("tests",))
                 if re.search(r"mg_env\.(agents|dataset_tools)\b|except ImportError:\n\s+from (agents|dataset_tools)",
                              p.read_text()) and p.name != "test_packaging.py"]
    assert offenders == [], offenders


def test_the_core_never_imports_the_tools():
    """mg_env is the bottom of the house: it imports neither agents nor dataset_tools."""
    offenders = [str(p.relative_to(ROOT)) for p in _py_files(("mg_env",))
                 if re.search(r"^\s*(from|import) (agents|dataset_tools)\b", p.read_text(), re.M)]
    assert offenders == [], offenders


def test_comments_cite_sources_in_the_repo_or_papers():
    missing_doc = "RESEARCH" + ".md"  # a notes file of the build machine, not part of the repository
    assert not (ROOT / missing_doc).exists()
    offenders = [str(p.relative_to(ROOT)) for p in _py_files(PACKAGE_DIRS + SCRIPT_DIRS) if missing_doc in p.read_text()]
    assert offenders == [], offenders


CHECK = r'''
import json, os, sys
from pathlib import Path
import agents, dataset_tools, mg_env
for m in (mg_env, agents, dataset_tools):
    assert Path(m.__file__).is_relative_to(sys.prefix), m.__file__
from agents.base import Agent, make_agent  # noqa: F401
import agents.evaluate, agents.samples, agents.retrieval  # noqa: E401,F401  (they use the dataset format)
from dataset_tools.build import main
from dataset_tools.synth.contacts import load_candidates
from mg_env.datasets import load_dataset
print("candidates", {h: len(load_candidates(h)) for h in ("allegro", "shadow", "panda")})
out = Path("ds")
assert main(["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "1", "--out", str(out)]) == 0
ds = load_dataset(out)
print("grasps", len(ds.grasps), "conversations", len(ds.conversations))
assert len(ds.grasps) == 1 and len(ds.conversations) >= 5
from agents.samples import load_samples
assert load_samples(out, split="all"), "no evaluation samples from the wheel's dataset tools"
# the shipped data and default checkpoints come with the wheel: by name, from any folder
v1 = load_dataset("multigraspset_v1")
assert Path(v1.root).is_relative_to(sys.prefix) and len(v1.grasps) == 5188, (v1.root, len(v1.grasps))
print("v1", len(v1.grasps))
import mg_env.objects as O
assert O.load_asset("mug_000").meta["collision"]["pinned"]
assert make_agent("graspllm").model is not None and make_agent("cvae").name == "cvae"
print("checkpoints ok")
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
    dist_info = "-".join(wheel.name.split("-")[:2]) + ".dist-info"
    assert {n.split("/")[0] for n in names} == {"mg_env", "agents", "dataset_tools", dist_info}
    for must in ("mg_env/assets/phrasings/en.json", "mg_env/assets/contact_candidates/allegro.json",
                 "mg_env/assets/geometry/mug_000.npz", "mg_env/_datasets/multigraspset_v1/grasps.parquet",
                 "agents/checkpoints/graspllm_cpu_mix_v1/model.safetensors",
                 "mg_env/datasets/conversations.py", "agents/base.py", "dataset_tools/build.py"):
        assert must in names, must
    # torch, sapien, ... come from the running interpreter's site-packages (a .pth file in the new venv),
    # so nothing is downloaded; --system-site-packages would see the *base* interpreter's packages when
    # the tests themselves run in a virtualenv. The developer's editable install is not seen: the .pth
    # files of a folder added this way are not processed.
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], check=True,
                          capture_output=True, text=True).stdout.strip()
    ours = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    (Path(site) / "outer_site.pth").write_text("\n".join(ours) + "\n")
    subprocess.run([sys.executable, *pip, "install", "--no-deps", "--no-build-isolation", "--target", site, str(wheel)],
                   check=True, capture_output=True)
    work.mkdir()
    env = {**os.environ, "MG_ENV_CACHE": str(tmp_path / "cache"), "MG_ENV_LIBRARY": str(tmp_path / "lib"),
           "PYTHONPATH": ""}
    r = subprocess.run([py, "-c", CHECK], cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert "grasps 1" in r.stdout and "v1 5188" in r.stdout and "checkpoints ok" in r.stdout
