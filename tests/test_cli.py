"""The commands as a careless user meets them (mg_env.cli's convention): a bad flag value, a missing
file, a folder that is not a dataset, an unknown agent or hand, a folder we did not create is one
line on stderr naming the flag and what is allowed, exit code 2, never a traceback; a bug still is
a traceback. In-process through `run(main, argv)`, before any physics runs."""
from __future__ import annotations

import importlib
import importlib.util
import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from mg_env.cli import Parser, UsageError, about, arg, int_at_least, parser_from_dataclass, run

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = str(ROOT / "tests" / "fixtures" / "synth_dataset")
COMMANDS = ["agents.evaluate", "agents.report", "agents.train_cvae", "agents.refiner.train", "agents.refiner.gate",
            "agents.refiner.landscape", "agents.graspllm.train", "agents.graspllm.pretrain", "agents.graspllm.ablate",
            "dataset_tools.build", "dataset_tools.import_mesh", "dataset_tools.rejudge", "dataset_tools.recheck",
            "dataset_tools.merge", "dataset_tools.synth.cross_check", "dataset_tools.card"]
SCRIPTS = sorted(str(p.relative_to(ROOT)) for d in ("bench", "examples") for p in (ROOT / d).glob("*.py"))


def one_line(capsys, *names: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ": error: " in err and "Traceback" not in err, err
    for n in names:
        assert n in err, err
    return err


@pytest.fixture
def folders(tmp_path):
    """A folder of someone else's files, a folder that is a dataset by its look only, a broken build."""
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("mine")
    empty = tmp_path / "empty"
    empty.mkdir()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "build.json").write_text("{not json")
    return {"foreign": str(foreign), "empty": str(empty), "broken": str(broken), "out": str(tmp_path / "out")}


# (command, argv, what the line must name); {foreign} etc. are the `folders` above
CASES = [
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--limit", "-3"], "--limit"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--seed", "-1"], "--seed"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--threads", "0"], "--threads"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--num-envs", "0"], "--num-envs"),
    ("agents.evaluate", ["--agent", "nope", "--dataset", FIXTURE, "--out", "{out}"], "--agent: unknown agent 'nope'"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--hands", "ability"],
     "--hands: unknown hand 'ability'"),
    ("agents.evaluate", ["--agent", "random", "--dataset", "{empty}", "--out", "{out}"], "--dataset: "),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{out}", "--split", "all",
                         "--objects", "nope"], "--objects: ['nope'] not in dataset"),
    ("agents.evaluate", ["--agent", "retrieval", "--agent-arg", "hands=[panda", "--dataset", FIXTURE, "--out", "{out}"],
     "--agent-arg 'hands=[panda': the value is not valid JSON"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "{foreign}"], "--out"),
    ("agents.evaluate", ["--agent", "random", "--dataset", FIXTURE, "--out", "/proc/x"], "--out"),
    ("agents.evaluate", ["--agent", "cvae", "--checkpoint", "{out}", "--dataset", FIXTURE, "--out", "{empty}"],
     "--checkpoint"),
    ("agents.report", ["{empty}"], "runs: "),
    ("agents.train_cvae", ["--dataset", FIXTURE, "--lr", "0"], "--lr"),
    ("agents.train_cvae", ["--dataset", "{empty}", "--out", "{out}"], "--dataset"),
    ("agents.refiner.train", ["--num-envs", "0"], "--num-envs"),
    ("agents.refiner.train", ["--rollout", "async"], "--rollout"),
    ("agents.refiner.train", ["--bases", 'reference:{{"shift": 0.02', "--out", "{out}"], "--bases"),
    ("agents.refiner.train", ["--hands", "ability", "--out", "{out}"], "--hands"),
    ("agents.refiner.train", ["--objects", "nope", "--out", "{out}"], "--objects"),
    ("agents.refiner.gate", ["--runs", "{empty}"], "--runs"),
    ("agents.refiner.gate", ["--runs", "{empty}", "--holdout", "1"], "--holdout"),
    ("agents.refiner.landscape", ["--run", "{empty}"], "--run"),
    ("agents.graspllm.train", ["--data", FIXTURE, "--out", "{out}", "--config", "huge"], "--config"),
    ("agents.graspllm.train", ["--data", FIXTURE, "--out", "{out}", "--set", "n_binz=64"], "--set"),
    ("agents.graspllm.train", ["--data", "{empty}", "--out", "{out}"], "--data"),
    ("agents.graspllm.pretrain", ["--threads", "0"], "--threads"),
    ("agents.graspllm.pretrain", ["--heads", "3"], "--heads"),
    ("agents.graspllm.pretrain", ["--probe-only", "--out", "{empty}"], "--probe-only"),
    ("agents.graspllm.ablate", ["--data", FIXTURE, "--out", "{out}", "--jobs", "0"], "--jobs"),
    ("agents.graspllm.ablate", ["--data", "{empty}", "--out", "{out}"], "--data"),
    ("dataset_tools.build", ["--out", "{out}", "--seed", "-1"], "--seed"),
    ("dataset_tools.build", ["--out", "{out}", "--hands", "pandaa", "--object-ids", "cube_4cm"], "unknown hand(s)"),
    ("dataset_tools.build", ["--out", "{foreign}", "--hands", "panda", "--object-ids", "cube_4cm"], "--out"),
    ("dataset_tools.build", ["--out", "{broken}", "--hands", "panda", "--object-ids", "cube_4cm"], "build.json"),
    ("dataset_tools.build", ["--out", "/proc/x", "--hands", "panda", "--object-ids", "cube_4cm"], "--out"),
    ("dataset_tools.build", ["--out", "{out}", "--llm-rewrite", "nope_module:fn"], "--llm-rewrite"),
    ("dataset_tools.import_mesh", ["{out}/mug.obj", "--category", "mug"], "mug.obj: no such file"),
    ("dataset_tools.import_mesh", ["{out}/mug.obj", "--category", "mug", "--density", "5"], "--density"),
    ("dataset_tools.rejudge", ["{empty}", "--out", "{out}"], "src: "),
    ("dataset_tools.rejudge", [FIXTURE, "--out", "{foreign}"], "--out"),
    ("dataset_tools.rejudge", [FIXTURE, "--out", "{out}", "--workers", "0"], "--workers"),
    ("dataset_tools.rejudge", [FIXTURE, "--out", FIXTURE], "is the source dataset"),
    ("dataset_tools.recheck", ["{empty}"], "root: "),
    ("dataset_tools.recheck", [FIXTURE, "--per-hand", "0"], "--per-hand"),
    ("dataset_tools.merge", ["{empty}", "--out", "{out}"], "sources: "),
    ("dataset_tools.merge", [FIXTURE, "--out", "{foreign}"], "--out"),
    ("dataset_tools.synth.cross_check", ["{empty}"], "dataset: "),
    ("dataset_tools.synth.cross_check", [FIXTURE, "--engine", "physx"], "--engine"),
    ("dataset_tools.card", ["{empty}"], "dirs: "),
]


@pytest.mark.parametrize("module, argv, named", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_a_user_mistake_is_one_line_and_exit_2(module, argv, named, folders, capsys):
    main = importlib.import_module(module).main
    with warnings.catch_warnings():  # a dataset's own warnings are not the error line
        warnings.simplefilter("ignore")
        assert run(main, [a.format(**folders) for a in argv]) == 2
    one_line(capsys, named)
    assert (Path(folders["foreign"]) / "todo.txt").read_text() == "mine"
    assert sorted(p.name for p in Path(folders["foreign"]).iterdir()) == ["todo.txt"]  # nothing written there


@pytest.mark.parametrize("module", COMMANDS)
def test_every_command_has_help_for_every_argument(module, capsys):
    assert run(importlib.import_module(module).main, ["--help"]) == 0  # Parser refuses an argument without help
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("script", SCRIPTS)
def test_bench_and_example_scripts_follow_the_pattern(script, capsys):
    spec = importlib.util.spec_from_file_location(f"_script_{Path(script).stem}", ROOT / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert run(mod.main, ["--help"]) == 0
    assert "usage:" in capsys.readouterr().out
    assert "raise SystemExit(run(main))" in (ROOT / script).read_text()


def test_report_reads_a_broken_summary_as_a_user_error(tmp_path, capsys):
    from agents.report import main

    (tmp_path / "summary.json").write_text("{")
    assert run(main, [str(tmp_path)]) == 2
    one_line(capsys, "runs: ", "summary.json is not valid JSON")


def test_a_bug_is_still_a_traceback(capsys):
    """A ValueError raised inside a library (here json) is not a user's mistake: it propagates."""
    def main(argv=None):
        Parser().parse_args(argv)
        json.loads("{")

    with pytest.raises(json.JSONDecodeError):
        run(main, [])

    def typo(argv=None):
        return {}["missing"]

    with pytest.raises(KeyError):
        run(typo, [])


def test_our_own_check_and_an_os_error_are_user_errors(tmp_path, capsys):
    def main(argv=None):
        with about("--data"):
            open(tmp_path / "nothing.txt")

    assert run(main, []) == 2
    one_line(capsys, "--data: ", "nothing.txt: no such file or directory")

    def check(argv=None):
        raise UsageError("--k must be even, got 3")

    assert run(check, []) == 2
    one_line(capsys, "--k must be even, got 3")


def test_parser_from_dataclass_declares_each_field_once():
    from dataclasses import dataclass

    @dataclass
    class Args:
        data: str = arg("", "dataset folder", required=True)
        steps: int = arg(10, "optimiser steps", type=int_at_least(1))
        rates: list[float] = arg([1.0, 2.0], "candidate rates")
        cap: int | None = arg(None, "stop after this many steps")
        fast: bool = arg(False, "skip the slow part")

    p = parser_from_dataclass(Args)
    a = Args(**vars(p.parse_args(["--data", "D", "--rates", "3", "--cap", "5", "--fast"])))
    assert a == Args(data="D", steps=10, rates=[3.0], cap=5, fast=True)
    assert Args().rates is not Args().rates  # a list default is a fresh list per instance
    with pytest.raises(SystemExit):
        p.parse_args(["--data", "D", "--steps", "0"])

    @dataclass
    class Bare:
        n: int = 3  # a comment is not a help string

    with pytest.raises(TypeError, match="no help string"):
        parser_from_dataclass(Bare).parse_args([])


def test_the_installed_console_script_gives_one_line():
    exe = shutil.which("mg-evaluate", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("mg-evaluate is not installed (pip install -e . installs the console scripts)")
    res = subprocess.run([exe, "--limit", "-3"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr == "mg-evaluate: error: argument --limit: must be >= 1, got -3\n", res.stderr
