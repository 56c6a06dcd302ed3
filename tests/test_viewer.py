"""The grasp viewer: site files from a dataset and from evaluation records, and a real headless
Chromium loading the pages (no JavaScript error, a screenshot, the expected number of meshes)."""
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mg_env.reference_grasps import far_away, good_grasps
from mg_env.vis.viewer import Entry, build_site, load_entries
from mg_env.vis.viewer.entries import pick
from mg_env.vis.viewer.__main__ import main as viewer_main

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
# Launch flags: headless, no sandbox (root in CI), software WebGL opted in explicitly (Chromium no
# longer falls back to SwiftShader silently), and nothing that reaches the network.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
                  "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-logging=stderr", "--v=0"]


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium: scripts/setup.sh installs Debian's chromium (apt-get install chromium), "
                "which this machine lacks or could not install")


def run_browser(url: str, *args: str, timeout: int = 120) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                               "--virtual-time-budget=20000", *args, url],
                              capture_output=True, text=True, timeout=timeout)


def body_attrs(dom: str) -> dict:
    tag = re.search(r"<body([^>]*)>", dom).group(1)
    return dict(re.findall(r'data-([\w-]+)="([^"]*)"', tag))


@pytest.fixture(scope="module")
def dataset_site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    build_site([FIXTURE], out, per_group=1, limit=4, progress=False)
    return out


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """A minimal records file: one good reference grasp and the same grasp 30 cm away (a failure)."""
    obj, g = good_grasps()["panda"]
    path = tmp_path_factory.mktemp("results") / "records.jsonl"
    rows = [{"hand": "panda", "object": obj, "grasp": g.to_vector().tolist(), "success": True, "level": "low",
             "instruction": "Pick up the cube."},
            {"hand": "panda", "object_id": obj, "grasp": far_away(g).to_vector().tolist(), "success": False,
             "failure": "no hand link touches the object after closing", "level": "mid", "pen_cm": 0.0}]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_dataset_site_has_gallery_pages_pictures_and_offline_plotly(dataset_site):
    index = (dataset_site / "index.html").read_text()
    pages = sorted((dataset_site / "grasps").glob("*.html"))
    assert len(pages) == 4 and index.count('class="card"') == 4
    assert "cdn" not in index.lower() and "http" not in pages[0].read_text().split("</head>")[0]
    assert (dataset_site / "assets" / "plotly.min.js").stat().st_size > 1_000_000
    for p in pages:
        for kind in ("thumb", "views"):
            assert (dataset_site / "img" / f"{p.stem}_{kind}.png").exists()
    page = pages[0].read_text()
    assert "Instruction" in page and "Contacts" in page
    assert any("touch" in p.read_text() for p in pages)  # a dexterous hand's contact text
    for text in [index] + [p.read_text() for p in pages]:  # the legacy lift protocol's field is not shown
        assert "lift_height" not in text
    # the badge is the stored verdict, labelled as such; each card names its dataset
    assert "stored verdict (judged on an unrecorded machine)" in page
    assert index.count("dataset: synth_dataset") == 4
    obj_js = list((dataset_site / "objects").glob("*.js"))
    assert obj_js and all("MG_OBJECTS" in f.read_text() for f in obj_js)


def test_expected_mesh_count_is_parts_plus_fingers(dataset_site):
    from mg_env.hands import get_hand
    from mg_env.objects import load_asset

    spec, asset = get_hand("allegro"), load_asset("mug_000")
    groups = {spec.finger_of_link(n) for n, link in spec.tree.links.items() if link.geoms}
    want = len(set(np.asarray(asset.face_parts).tolist())) + len(groups)  # 2 parts + palm and 4 fingers
    assert want == 7
    page = sorted((dataset_site / "grasps").glob("*mug_000_allegro*.html"))[0].read_text()
    assert f'data-expected-meshes="{want}"' in page


def test_records_open_in_the_viewer_with_filters_and_an_animated_failure(records, tmp_path):
    assert viewer_main([str(records), "--out", str(tmp_path), "--no-progress", "--animate", "1"]) == 0
    index = (tmp_path / "index.html").read_text()
    assert index.count('data-success="false"') == 1 and index.count('data-success="true"') == 1
    for key in ("source", "hand", "category", "success", "level"):
        assert f'id="f-{key}"' in index
    assert "no hand link touches" in index
    gifs = list((tmp_path / "img").glob("*_trial.gif"))
    assert len(gifs) == 1 and "-2_trial" in gifs[0].name  # the failure (record 2) is the one animated
    page = (tmp_path / "grasps" / gifs[0].name.replace("_trial.gif", ".html")).read_text()
    assert "re-simulated with the default protocol: failed" in page


def test_limit_spreads_over_objects_and_hands():
    """--limit 6 of five bottles x three hands: six objects, two per hand (not the first bottles')."""
    entries = [Entry(id=f"{o}-{h}-{k}", source="ds", hand=h, object_id=o, grasp=[], success=True)
               for o in ("bottle_000", "bottle_001", "bottle_002", "bottle_003", "bottle_004", "bottle_005")
               for h in ("allegro", "panda", "shadow") for k in range(4)]
    six = pick(entries, per_group=4, limit=6)
    assert len({e.object_id for e in six}) == 6
    assert sorted(e.hand for e in six) == ["allegro"] * 2 + ["panda"] * 2 + ["shadow"] * 2
    assert [e.id for e in six] == [e.id for e in pick(entries, per_group=4, limit=6)]  # seeded
    every = pick(entries, per_group=2, limit=1000)
    assert len(every) == 6 * 3 * 2 and len({e.id for e in every}) == len(every)


def test_badge_is_the_verdict_the_page_shows(tmp_path):
    """A record stored as a success whose re-simulation fails: badge, card and filter say failed
    (re-simulated here), and the stored verdict is shown too, labelled with its machine; without
    --animate the badge is the stored verdict, so labelled. Cards name the agent of run.json."""
    obj, g = good_grasps()["panda"]
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"agent": "my_agent", "machine": "Test CPU, 2 cores"}))
    record = {"hand": "panda", "object": obj, "grasp": far_away(g).to_vector().tolist(), "success": True}
    (run / "records.jsonl").write_text(json.dumps(record) + "\n")

    def built(animate: int) -> tuple[str, str]:
        site = tmp_path / f"site{animate}"
        assert viewer_main([str(run), "--out", str(site), "--no-progress", "--animate", str(animate)]) == 0
        (page,) = (site / "grasps").glob("*.html")
        return page.read_text(), (site / "index.html").read_text()

    page, index = built(animate=1)
    h1 = re.search(r"<h1.*?</h1>", page).group(0)
    assert "failed" in h1 and "re-simulated here" in h1 and "success" not in h1
    assert "Stored verdict (judged on Test CPU, 2 cores)</b>: success" in page and "verdicts differ" in page
    assert 'data-success="false"' in index and "0 of 1" in index  # re-simulated once, it did not hold here
    assert "agent: my_agent" in index and 'data-source="my_agent"' in index

    page, index = built(animate=0)
    h1 = re.search(r"<h1.*?</h1>", page).group(0)
    assert "success" in h1 and "stored verdict (judged on Test CPU, 2 cores)" in h1
    assert 'data-success="true"' in index and "re-simulated" not in index


def test_labels_stay_on_one_line(dataset_site):
    """Card labels (verdict, agent) and filter labels do not wrap: nowrap in the CSS, one .line each."""
    css = (dataset_site / "assets" / "style.css").read_text()
    assert re.search(r"\.card \.line \{[^}]*white-space: nowrap", css)
    assert re.search(r"\.filters label \{[^}]*white-space: nowrap", css)
    cards = re.findall(r'<div class="meta">(.*?)</a>', (dataset_site / "index.html").read_text())
    assert len(cards) == 4 and all(c.startswith('<div class="line"') for c in cards)


def test_bad_records_name_the_missing_field(tmp_path):
    p = tmp_path / "records.jsonl"
    p.write_text(json.dumps({"hand": "panda", "object": "cube_4cm", "success": True}) + "\n")
    with pytest.raises(ValueError, match="'grasp'"):
        load_entries(p)
    p.write_text(json.dumps({"hand": "panda", "object": "cube_4cm", "success": True, "grasp": [0.0] * 3}) + "\n")
    with pytest.raises(ValueError, match="needs 7"):
        load_entries(p)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="records.jsonl"):
        load_entries(empty)
    with pytest.raises(FileNotFoundError, match="name of a shipped dataset"):
        load_entries("no_such_dataset")


@pytest.mark.slow
def test_grasp_page_in_headless_chromium(dataset_site, tmp_path):
    page = sorted((dataset_site / "grasps").glob("*mug_000*.html"))[0]
    url = page.resolve().as_uri()
    r = run_browser(url, "--dump-dom")
    assert r.returncode == 0, r.stderr[-2000:]
    attrs = body_attrs(r.stdout)
    assert attrs.get("ready") == "1", r.stderr[-2000:]
    assert json.loads(attrs["errors"].replace("&quot;", '"')) == []
    assert "Uncaught" not in r.stderr
    plot = re.search(r'<div id="plot"([^>]*)>', r.stdout).group(1)
    plot_attrs = dict(re.findall(r'data-([\w-]+)="([^"]*)"', plot))
    assert int(plot_attrs["meshes"]) == int(plot_attrs["expected-meshes"]) >= 3
    assert int(plot_attrs["gl-objects"]) >= int(plot_attrs["meshes"])  # drawn by WebGL, not just listed

    shot = tmp_path / "grasp.png"
    r = run_browser(url, f"--screenshot={shot}", "--window-size=1300,900")
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    plot_area = img[110:620, 20:655]  # where #plot sits in this layout
    assert plot_area.std() > 10  # not a blank canvas: the meshes are drawn


@pytest.mark.slow
def test_gallery_filters_in_headless_chromium(records, tmp_path):
    build_site([records], tmp_path, progress=False)
    url = (tmp_path / "index.html").resolve().as_uri()
    for frag, shown in (("", 2), ("#success=false", 1), ("#level=mid&success=true", 0)):
        r = run_browser(url + frag, "--dump-dom")
        attrs = body_attrs(r.stdout)
        assert attrs.get("errors") == "[]" and int(attrs["shown"]) == shown, (frag, attrs)
