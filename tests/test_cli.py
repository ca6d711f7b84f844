import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import frames_digest

DRIVE = [sys.executable, "-m", "drive"]
TINY = ["--scenario", "highway-fast", "--duration", "6", "--no-progress"]


def run(*args, check=True):
    result = subprocess.run([*DRIVE, *args], capture_output=True, text=True, timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(result.stderr)
    return result


def test_help_explains_every_option():
    out = run("collect", "--help").stdout
    for option in (
        "--expert",
        "--episodes",
        "--workers",
        "--resume",
        "--overwrite",
        "--target-speeds",
        "--lanes",
    ):
        assert option in out
    assert "m/s" in out and "default" in out


def test_every_subcommand_help_renders():
    import argparse

    from drive.cli import build_parser

    def walk(parser, name):
        text = parser.format_help()  # argparse %-formats every help text here
        assert "usage:" in text, name
        if name != "drive":  # each command shows how it is run
            assert f"examples:\n    {name} " in text, name
        yield name
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    yield from walk(sub, f"{name} {sub_name}")

    names = list(walk(build_parser(), "drive"))
    assert {"drive eval", "drive collect", "drive train bc", "drive finetune", "drive pipeline"} <= set(names)


def test_sac_names_its_bc_pull_bc_weight():
    from drive.cli import build_parser

    args = build_parser().parse_args(
        ["finetune", "sac", "--init", "none", "--out", "x", "--bc-weight", "0.3"]
    )
    assert args.kl_weight == 0.3


def test_dagger_balances_its_labels_by_default_and_bc_does_not():
    from drive.cli import build_parser
    from drive.dagger import CLASS_BALANCE

    parser = build_parser()
    assert (
        parser.parse_args(["train", "dagger", "--init", "p", "--out", "x"]).class_balance == CLASS_BALANCE > 0
    )
    assert parser.parse_args(["train", "bc", "--dataset", "d", "--out", "x"]).class_balance == 0


def test_collect_info_refuse_resume_overwrite(tmp_path):
    out = tmp_path / "ds"
    run("collect", "--episodes", "2", "--out", str(out), *TINY)
    info = run("dataset", "info", str(out)).stdout
    assert "episodes    2" in info and "IDLE" in info
    refused = run("collect", "--episodes", "2", "--out", str(out), *TINY, check=False)
    assert refused.returncode != 0 and "--resume" in refused.stderr and "Traceback" not in refused.stderr
    before = frames_digest(out)
    run("collect", "--episodes", "3", "--out", str(out), "--resume", *TINY)
    assert "episodes    3" in run("dataset", "info", str(out)).stdout
    run("collect", "--episodes", "1", "--out", str(out), "--overwrite", *TINY)
    assert "episodes    1" in run("dataset", "info", str(out)).stdout
    assert before != frames_digest(out)


def test_a_folder_of_other_files_is_named_as_such_and_kept(tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    refused = run("collect", "--episodes", "1", "--out", str(notes), *TINY, check=False)
    assert refused.returncode == 2 and "holds files that are not a dataset (todo.txt)" in refused.stderr
    assert "already holds" not in refused.stderr and (notes / "todo.txt").read_text() == "keep me"


def test_training_shows_its_bar_not_sb3_tables_unless_verbose(tmp_path):
    data = tmp_path / "ds"
    run("collect", "--episodes", "2", "--out", str(data), *TINY)
    train = ["train", "bc", "--dataset", str(data), "--epochs", "2", "--no-progress"]
    quiet = run(*train, "--out", str(tmp_path / "quiet"))
    assert len(quiet.stdout.strip().splitlines()) == 1, quiet.stdout  # the closing line
    assert (tmp_path / "quiet" / "logs" / "progress.csv").is_file()
    verbose = run("--verbose", *train, "--out", str(tmp_path / "verbose"))
    assert "| bc/" in verbose.stdout and "val_loss" in verbose.stdout  # SB3's table


def test_same_command_twice_gives_identical_frames_and_workers_do_not_matter(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    run("collect", "--episodes", "3", "--out", str(a), *TINY)
    run("collect", "--episodes", "3", "--out", str(b), "--workers", "2", *TINY)
    assert frames_digest(a) == frames_digest(b)


def test_the_default_core_gives_the_exact_cores_datasets_and_the_planner_its_simulator(tmp_path):
    """Left to choose, collect runs on the batched core and writes the exact core's dataset; an expert that
    reads highway-env's simulator gets the exact core without being asked."""
    default, exact = tmp_path / "default", tmp_path / "exact"
    run("collect", "--episodes", "3", "--out", str(default), *TINY)
    run("collect", "--episodes", "3", "--out", str(exact), "--sim", "fast", *TINY)
    assert frames_digest(default) == frames_digest(exact)
    planner = tmp_path / "planner"
    run(
        "collect",
        "--expert",
        "planner",
        "--episodes",
        "1",
        "--out",
        str(planner),
        *TINY[:2],
        "--duration",
        "2",
    )
    assert "episodes    1" in run("dataset", "info", str(planner)).stdout


def test_resumed_dataset_equals_one_collected_in_one_go(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    run("collect", "--episodes", "3", "--out", str(whole), *TINY)
    run("collect", "--episodes", "1", "--out", str(parts), *TINY)
    run("collect", "--episodes", "3", "--out", str(parts), "--resume", *TINY)
    assert frames_digest(whole) == frames_digest(parts)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "motorway"], "invalid choice"),
        (["--expert", "pilot"], "unknown expert"),
        (["--expert", "pursuit", "--action", "discrete"], "--action continuous"),
        (["--episodes", "0"], "at least 1"),
        (["--out", "/proc/forbidden/ds"], "cannot write"),
        (["--target-speeds", "fast"], "comma-separated"),
        (["--episode", "1"], "unrecognized arguments: --episode"),  # no prefix matching
    ],
)
def test_bad_arguments_give_one_line_errors(args, message, tmp_path):
    argv = ["collect", "--no-progress", *args]
    if "--out" not in args:
        argv += ["--out", str(tmp_path / "x")]
    result = run(*argv, check=False)
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len([line for line in result.stderr.strip().splitlines() if line.strip()]) <= 3


def test_killed_collection_loads_and_resumes(tmp_path):
    from drive.dataset import load_demonstrations, open_lerobot

    out = tmp_path / "ds"
    proc = subprocess.Popen(
        [*DRIVE, "collect", "--episodes", "40", "--commit-every", "1", "--out", str(out), *TINY],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "meta" / "drive.json").exists():
        time.sleep(0.2)
    time.sleep(1.5)  # let it get into the middle of later commits
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "meta" / "drive.json").exists(), "no commit happened before the kill"
    # Straight after the kill, LeRobot itself loads the dataset, with complete episodes only.
    committed = open_lerobot(out).num_episodes
    assert 1 <= committed < 40
    demos = load_demonstrations(out)
    assert demos.dones.sum() == demos.n_episodes == committed
    run(
        "collect",
        "--episodes",
        "5" if committed < 5 else str(committed + 1),
        "--out",
        str(out),
        "--resume",
        *TINY,
    )
    assert load_demonstrations(out).n_episodes == max(5, committed + 1)


def test_a_long_job_says_early_how_long_it_will_take(monkeypatch, caplog):
    import logging

    import drive.runs
    from drive.runs import Progress

    clock = iter([0.0, 1.0, 10.0, 11.0, 12.0])
    monkeypatch.setattr(drive.runs.time, "monotonic", lambda: next(clock))
    with caplog.at_level(logging.INFO, logger="drive.runs"):
        bar = Progress(total=100, desc="rule (counting)", unit="ep", disable=True)  # hidden: it still says
        bar.update(1)  # 1 s in: too early to judge
        bar.update(1)  # 2% done after 10 s: 98 to go at 5 s each
        bar.update(1)
        bar.update(1)
    said = [r.getMessage() for r in caplog.records]
    assert said == ["rule (counting): about 8 min 10 s to go (10 s so far for 2 of 100 ep)"]


def test_a_hidden_bar_updated_to_a_total_so_far_counts_each_step_once(monkeypatch, caplog):
    import logging

    import drive.runs
    from drive.runs import Progress

    clock = iter([0.0, 1.0, 10.0, 11.0, 12.0])
    monkeypatch.setattr(drive.runs.time, "monotonic", lambda: next(clock))
    with caplog.at_level(logging.INFO, logger="drive.runs"):
        bar = Progress(total=100, desc="ppo steps", unit="step", disable=True)
        for done in (1, 2, 3, 4):  # as fine-tuning's callback drives it: up to the steps taken so far
            bar.update(done - bar.n)
    said = [r.getMessage() for r in caplog.records]
    assert said == ["ppo steps: about 8 min 10 s to go (10 s so far for 2 of 100 step)"] and bar.n == 4


def test_bars_of_lockstep_episodes_wait_past_the_first_batch_to_tell(monkeypatch, caplog):
    import logging

    import drive.runs
    from drive.runs import Progress

    clock = iter(float(t) for t in range(0, 1000, 10))
    monkeypatch.setattr(drive.runs.time, "monotonic", lambda: next(clock))
    with caplog.at_level(logging.INFO, logger="drive.runs"):
        bar = Progress(total=8, desc="collect rule", unit="ep", disable=True, tell_at=0.25)
        bar.update(1)  # the first crash of the batch: 1 of 8 is short of a quarter
        bar.update(1)
        bar.update(1)
    said = [r.getMessage() for r in caplog.records]
    assert said == ["collect rule: about 1 min 0 s to go (20 s so far for 2 of 8 ep)"]
