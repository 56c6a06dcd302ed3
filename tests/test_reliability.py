"""Long jobs lose nothing: a killed build's workers die with it, a corrupted or foreign shard is found
and rebuilt, and a rerun over a bad shard never leaves a dataset that loaded before unloadable."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from dataset_tools import build as B
from mg_env.datasets import load_dataset

PARAMS = {"batch": 8, "steps": 30, "max_rounds": 1}  # tiny budgets: seconds per shard
OBJS, HANDS = ["cube_4cm"], ["panda"]


def _rows(d: Path) -> list[dict]:
    return pq.read_table(d / "grasps.parquet").to_pylist()


def test_a_corrupted_shard_is_rebuilt_and_the_old_dataset_stays_loadable(tmp_path):
    out = tmp_path / "ds"
    B.build(HANDS, OBJS, 2, out, seed=3, params=PARAMS, progress=False)
    before = _rows(out)
    shard = B.shard_path(out, OBJS[0], HANDS[0], ".parquet")
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte
    shard.write_bytes(bytes(data[: len(data) - 7]))  # and a torn end
    assert B._unusable_shards(out, json.loads((out / "build.json").read_text()))
    B.build(HANDS, OBJS, 2, out, seed=3, params=PARAMS, progress=False)
    assert _rows(out) == before  # rebuilt from the same seed: the same grasps
    assert len(load_dataset(out).grasps) == len(before)


def test_a_foreign_shard_is_not_adopted(tmp_path):
    out = tmp_path / "ds"
    B.build(HANDS, OBJS, 1, out, seed=3, params=PARAMS, progress=False)
    request = json.loads((out / "build.json").read_text())
    stats = B.shard_path(out, OBJS[0], HANDS[0], ".json")
    stats.write_text(json.dumps({**json.loads(stats.read_text()), "seed": 12345}))  # what a killed seed's worker writes
    assert list(B._unusable_shards(out, request).values()) == ["cube_4cm__panda: built with other parameters or seed"]


@pytest.mark.slow
def test_a_killed_builds_workers_die_with_it(tmp_path):
    """kill -9 of the build while its pool works: no worker lives on to write into the folder."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "dataset_tools.build", "--object-ids", "cube_4cm", "sphere_6cm", "--hands", "panda",
           "--grasps-per-object", "2", "--workers", "2", "--seed", "0", "--out", str(out)]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def children() -> list[int]:
        pids = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == parent.pid:
                        pids.append(int(d.name))
                except (OSError, IndexError, ValueError):
                    pass
        return pids

    deadline = time.time() + 120
    while len(children()) < 2 and time.time() < deadline and parent.poll() is None:
        time.sleep(0.2)
    workers = children()
    assert len(workers) >= 2, "the pool never started"
    time.sleep(2.0)  # the workers are importing / synthesising
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [p for p in workers if Path(f"/proc/{p}").exists()
                 and (Path(f"/proc/{p}") / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert not alive, f"workers {alive} outlived the killed build"
