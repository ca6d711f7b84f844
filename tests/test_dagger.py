"""DAgger: schedules, the mixture's labels, the aggregate dataset, the per-round table, a real kill and resume."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drive.dagger import MixturePolicy, beta_for_round
from drive.dataset import load_demonstrations

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
DRIVE = [sys.executable, "-m", "drive"]


def run(*args: str, rc: int = 0) -> subprocess.CompletedProcess:
    result = subprocess.run([*DRIVE, *args], capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == rc, result.stdout[-2000:] + result.stderr[-2000:]
    return result


def test_beta_schedules():
    assert [beta_for_round("linear", r, 4, 0.5) for r in range(1, 5)] == [0.75, 0.5, 0.25, 0.0]
    assert [beta_for_round("exponential", r, 4, 0.5) for r in range(1, 4)] == [0.5, 0.25, 0.125]
    assert beta_for_round("constant", 3, 4, 0.3) == 0.3


class _Constant:
    def __init__(self, action):
        self.action = action

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.int64(self.action), state


def test_mixture_acts_by_beta_and_always_records_the_expert_label():
    mixture = MixturePolicy(
        _Constant(0), _Constant(4), beta=0.3, round_number=2, rng=np.random.default_rng(0)
    )
    executed = [int(mixture.predict(None)[0]) for _ in range(2000)]
    extras = mixture.episode_extras()
    assert (extras["labels"] == 4).all() and extras["round"] == 2
    learner_share = extras["learner_acted"].mean()
    assert learner_share == pytest.approx(0.7, abs=0.04)
    assert all((a == 0) == acted for a, acted in zip(executed, extras["learner_acted"]))


@pytest.fixture(scope="module")
def bc_policy(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dagger")
    run(
        "collect",
        "--expert",
        "rule",
        "--episodes",
        "6",
        "--duration",
        "8",
        "--out",
        str(root / "demos"),
        "--no-progress",
    )
    run(
        "train",
        "bc",
        "--dataset",
        str(root / "demos"),
        "--out",
        str(root / "bc"),
        "--epochs",
        "3",
        "--ensemble",  # one rough fit: a learner that still makes the mistakes DAgger's tests look for
        "1",
        "--no-progress",
    )
    return root / "bc"


DAGGER = [
    "--duration",
    "8",
    "--rounds",
    "2",
    "--episodes-per-round",
    "3",
    "--eval-episodes",
    "3",
    "--epochs",
    "2",
    "--no-progress",
]


def test_dagger_aggregates_labelled_rounds_and_tables_them(bc_policy, tmp_path):
    out = tmp_path / "dagger"
    run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(out))
    rows = list(csv.DictReader((out / "rounds.csv").open()))
    assert [int(r["round"]) for r in rows] == [1, 2]
    assert [float(r["beta"]) for r in rows] == [0.5, 0.0]
    for key in ("collision_rate", "return_mean", "expert_agreement", "learner_share"):
        assert key in rows[0]
    assert float(rows[1]["learner_share"]) == 1.0  # beta 0: the learner drives every step
    demos = load_demonstrations(out / "dataset")
    assert demos.n_episodes == 6 + 3 + 3
    assert sorted(set(demos.rounds.tolist())) == [0, 1, 2]
    assert not demos.learner_acted[demos.rounds == 0].any() and demos.learner_acted[demos.rounds == 2].all()
    assert (out / "model.zip").is_file() and (out / "rounds" / "round-2" / "model.zip").is_file()


def test_an_interrupted_dagger_run_resumes_from_its_last_round(bc_policy, tmp_path):
    out = tmp_path / "killed"
    process = subprocess.Popen(
        [*DRIVE, "train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(out)],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 300
    while not (out / "rounds.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert len(list(csv.DictReader((out / "rounds.csv").open()))) == 1
    result = run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(out))
    assert "resuming" in result.stderr
    rows = list(csv.DictReader((out / "rounds.csv").open()))
    assert [int(r["round"]) for r in rows] == [1, 2]
    assert load_demonstrations(out / "dataset").n_episodes == 12
    clean = tmp_path / "clean"
    run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(clean))
    clean_rows = list(csv.DictReader((clean / "rounds.csv").open()))
    for key in (
        "collision_rate",
        "return_mean",
        "dataset_frames",
        "val_loss",
        "episodes_added",
        "learner_share",
    ):
        assert [r[key] for r in rows] == [r[key] for r in clean_rows], key


def test_a_round_killed_after_writing_its_episodes_reports_them(bc_policy, tmp_path):
    # A kill between appending a round's episodes and finishing the round: the resumed round rolls out
    # nothing new, yet its row must count and score the episodes the dataset already holds.
    clean = tmp_path / "clean"
    run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(clean))
    clean_rows = list(csv.DictReader((clean / "rounds.csv").open()))
    rewound = clean  # rewound in place: the run's settings include its folder
    state = json.loads((rewound / "dagger-state.json").read_text())
    state.update(completed_round=1, rounds=state["rounds"][:1], policy=str(rewound / "rounds" / "round-1"))
    state.pop("finished")  # killed in round 2: the run never finished
    # Labels from a rule with other thresholds must not be mixed with this rule's.
    state["config"]["expert_settings"]["brake_ttc_s"] += 1.0
    (rewound / "dagger-state.json").write_text(json.dumps(state))
    result = run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(rewound), rc=2)
    assert "other settings" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "expert_settings.brake_ttc_s" in result.stderr
    state["config"]["expert_settings"]["brake_ttc_s"] -= 1.0
    # A run recorded before a setting existed ran as its default does: it resumes at the default only.
    del state["config"]["fit"]["lr_drops"]
    (rewound / "dagger-state.json").write_text(json.dumps(state))
    result = run(
        "train", "dagger", "--init", str(bc_policy), *DAGGER, "--lr-drops", "1", "--out", str(rewound), rc=2
    )
    assert "fit.lr_drops 0 there, 1 here" in result.stderr
    # Except the prior correction, on by default since it came in: class-balanced fits before it had none.
    del state["config"]["fit"]["prior_correction"]
    (rewound / "dagger-state.json").write_text(json.dumps(state))
    result = run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(rewound), rc=2)
    assert "fit.prior_correction false there, true here" in result.stderr
    state["config"]["fit"]["prior_correction"] = True
    (rewound / "dagger-state.json").write_text(json.dumps(state))
    run("train", "dagger", "--init", str(bc_policy), *DAGGER, "--out", str(rewound))
    card = json.loads((rewound / "rounds" / "round-2" / "model_card.json").read_text())
    assert card["expert"] == "rule" and card["expert_settings"] == state["config"]["expert_settings"]
    rows = list(csv.DictReader((rewound / "rounds.csv").open()))
    assert load_demonstrations(rewound / "dataset").n_episodes == 12
    for key in ("episodes_added", "learner_share", "expert_agreement", "dataset_frames"):
        assert [r[key] for r in rows] == [r[key] for r in clean_rows], key
    assert rows[1]["episodes_added"] == "3"


def test_dagger_rejects_a_reference_policy_as_expert(bc_policy, tmp_path):
    result = run(
        "train", "dagger", "--init", str(bc_policy), "--expert", "idle", "--out", str(tmp_path / "x"), rc=2
    )
    assert "not an expert" in result.stderr


def test_a_dagger_start_without_demonstrations_writes_nothing_and_the_fixed_command_runs(bc_policy, tmp_path):
    out = tmp_path / "dagger"
    missing = str(tmp_path / "none")
    result = run(
        "train", "dagger", "--init", str(bc_policy), "--dataset", missing, *DAGGER, "--out", str(out), rc=2
    )
    assert "holds no dataset" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()
    demos = str(bc_policy.parent / "demos")
    denser = ["--dataset", demos, *DAGGER, "--density", "1.5", "--out", str(out)]
    result = run("train", "dagger", "--init", str(bc_policy), *denser, rc=2)
    assert "vehicles_density None there, 1.5 here" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()
    run("train", "dagger", "--init", str(bc_policy), "--dataset", demos, *DAGGER, "--out", str(out))
    assert (out / "model.zip").is_file()


def _crash_decision(scenario, seed: int, prefix: list[int]) -> int | None:
    """The decision at which the episode of `seed` crashes when it executes `prefix` and the rule drives on,
    stepped on one env by hand."""
    from drive.envs import make_env
    from drive.experts import make_expert

    env = make_env(scenario)
    try:
        obs, _ = env.reset(seed=seed)
        expert, state = make_expert("rule", scenario, env, rng=np.random.default_rng([seed, 0x5EED])), None
        for decision in range(10_000):
            label, state = expert.predict(obs, state=state, deterministic=True)
            action = prefix[decision] if decision < len(prefix) else int(label)
            obs, _, terminated, truncated, info = env.step(action)
            if info.get("crashed"):
                return decision
            if terminated or truncated:
                return None
    finally:
        env.close()
    raise AssertionError("the episode did not end")


@pytest.fixture(scope="module")
def replayed_run(bc_policy, tmp_path_factory) -> Path:
    """One DAgger round of the learner alone, with critical frames and escape labels."""
    out = tmp_path_factory.mktemp("replayed") / "run"
    args = ["--rounds", "1", "--episodes-per-round", "24", "--beta", "constant", "--beta-value", "0"]
    run(
        "train",
        "dagger",
        "--init",
        str(bc_policy),
        *DAGGER,
        *args,
        "--critical-weight",
        "20",
        "--escape-labels",
        "--out",
        str(out),
    )
    return out


def test_critical_frames_are_the_disagreements_whose_crash_the_label_avoids(replayed_run):
    """Every disagreement of the learner, checked by hand: critical exactly where its action, with the rule
    driving on, crashes within the horizon and the rule's own label does not."""
    from drive.bc import decision_index
    from drive.envs import ScenarioConfig

    out = replayed_run
    found = json.loads((out / "dagger-state.json").read_text())["critical_frames"]["1"]
    assert int(next(csv.DictReader((out / "rounds.csv").open()))["critical_frames"]) == len(found)
    demos = load_demonstrations(out / "dataset")
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    decisions, executed = decision_index(demos.episode_index), demos.executed_actions.reshape(-1)
    expected = []
    for seed in np.unique(demos.seeds[demos.rounds == 1]):
        frames = np.flatnonzero(demos.seeds == seed)
        actions = [int(a) for a in executed[frames]]
        for i in frames[executed[frames] != demos.actions[frames]]:
            t = int(decisions[i])
            own, label = (
                _crash_decision(scenario, int(seed), actions[: t + 1]),
                _crash_decision(scenario, int(seed), actions[:t]),
            )
            if own is not None and own <= t + 5 and not (label is not None and label <= t + 5):
                expected.append([int(seed), t])
    assert expected, "the learner made no costly mistake to find: the test checks nothing"
    assert sorted(found) == sorted(expected)


def test_escape_labels_are_the_actions_that_leave_the_rule_no_crash(replayed_run):
    """Every state in the last five decisions of every crashed episode, the rule's demonstrations' and the
    learner's, checked by hand: an escape exactly where the rule's label, with the rule driving on, crashes
    within the horizon, labelled with the first action of ESCAPE_ORDER after which the rule does not crash."""
    from drive.bc import decision_index
    from drive.dagger import ESCAPE_ORDER
    from drive.envs import ScenarioConfig

    found = json.loads((replayed_run / "dagger-state.json").read_text())["escape_labels"]
    assert int(next(csv.DictReader((replayed_run / "rounds.csv").open()))["escape_labels"]) == len(found["1"])
    demos = load_demonstrations(replayed_run / "dataset")
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    decisions, executed = decision_index(demos.episode_index), demos.executed_actions.reshape(-1)
    expected: dict[str, list[list[int]]] = {"0": [], "1": []}
    for r in (0, 1):
        for seed in np.unique(demos.seeds[(demos.rounds == r) & demos.crashed]):
            frames = np.flatnonzero((demos.rounds == r) & (demos.seeds == seed))
            actions = [int(a) for a in executed[frames]]
            crash = int(decisions[frames[demos.crashed[frames]][0]])
            for t in range(max(0, crash - 4), crash + 1):
                label = int(demos.actions[frames[t]])
                own = _crash_decision(scenario, int(seed), [*actions[:t], label])
                if own is None or own > t + 5:
                    continue
                escape = next(
                    (
                        a
                        for a in ESCAPE_ORDER
                        if a != label and _crash_decision(scenario, int(seed), [*actions[:t], a]) is None
                    ),
                    None,
                )
                if escape is not None:
                    expected[str(r)].append([int(seed), t, escape])
    assert expected["1"], "no state the rule fails to escape: the test checks nothing"
    assert {r: sorted(f) for r, f in found.items()} == {r: sorted(f) for r, f in expected.items()}


def test_replays_that_compare_meta_actions_refuse_continuous_actions():
    from drive.dagger import DAggerConfig
    from drive.envs import ScenarioConfig

    continuous = ScenarioConfig(action="continuous")
    with pytest.raises(ValueError, match="--escape-labels tries every meta-action"):
        DAggerConfig(scenario=continuous, expert="pursuit", escape_labels=True)
    with pytest.raises(ValueError, match="--critical-weight compares meta-actions"):
        DAggerConfig(scenario=continuous, expert="pursuit", critical_weight=20)
    DAggerConfig(scenario=continuous, expert="pursuit")  # neither asked: fine
