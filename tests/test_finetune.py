"""Fine-tuning: BC weights in, the guards, the demo buffer, periodic evaluation, bad input."""

import csv
import dataclasses
import json
import os
import pickle
import random
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from drive.bc import BCConfig, FitConfig, train_bc
from drive.collect import CollectConfig, collect
from drive.envs import ScenarioConfig, make_env
from drive.finetune import (
    DemoMixReplayBuffer,
    FinetuneConfig,
    _kl_weight,
    _set_actor_frozen,
    best_of,
    finetune,
)
from drive.policies import load_model, new_model, read_card
from drive.seeding import SEED_RANGES

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
TINY = ScenarioConfig(name="highway-fast", duration_s=6)


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ft")
    collect(CollectConfig(scenario=TINY, expert="rule", n_episodes=4, out=root / "rule", progress=False))
    collect(
        CollectConfig(
            scenario=TINY.replace(action="continuous"),
            expert="pursuit",
            n_episodes=3,
            out=root / "pursuit",
            progress=False,
        )
    )
    quick = FitConfig(n_epochs=2, batch_size=32)
    train_bc(BCConfig(dataset=root / "rule", out=root / "bc", fit=quick, progress=False))
    train_bc(
        BCConfig(dataset=root / "pursuit", out=root / "sac-bc", algorithm="sac", fit=quick, progress=False)
    )
    train_bc(
        BCConfig(dataset=root / "pursuit", out=root / "td3-bc", algorithm="td3", fit=quick, progress=False)
    )
    return {
        "bc": root / "bc",
        "sac-bc": root / "sac-bc",
        "td3-bc": root / "td3-bc",
        "rule": root / "rule",
        "pursuit": root / "pursuit",
    }


def _drive(*args: str) -> subprocess.CompletedProcess:
    """`drive ARGS` in a fresh process, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "drive", *args], capture_output=True, text=True, env=ENV, check=False
    )


def _small(**changes) -> FinetuneConfig:
    base = {
        "scenario": TINY,
        "total_timesteps": 96,
        "n_envs": 1,
        "n_steps": 32,
        "batch_size": 16,
        "critic_warmup_steps": 32,
        "eval_every": 64,
        "n_eval_episodes": 2,
        "n_eval_workers": 1,
        "progress": False,
    }
    return FinetuneConfig(**{**base, **changes})


def _small_sac(policies: dict[str, Path], out: Path, **changes) -> FinetuneConfig:
    """64 steps of SAC from the BC actor with its demonstrations: a 16-step warm-up, one evaluation at the end."""
    settings = {
        "algorithm": "sac",
        "scenario": TINY.replace(action="continuous"),
        "init": policies["sac-bc"],
        "out": out,
        "demo_dataset": policies["pursuit"],
        "total_timesteps": 64,
        "critic_warmup_steps": 16,
        "eval_every": 64,
    }
    return _small(**{**settings, **changes})


def test_ppo_starts_from_the_bc_weights_and_evaluates_on_schedule(policies, tmp_path):
    from stable_baselines3 import PPO

    # Two rollouts of warm-up, so the KL regulariser must also sit out rollouts while the actor is frozen.
    result = finetune(
        _small(
            algorithm="ppo",
            init=policies["bc"],
            out=tmp_path / "ppo",
            kl_weight=0.5,
            kl_decay_steps=1000,
            critic_warmup_steps=64,
            total_timesteps=128,
        )
    )
    start = PPO.load(tmp_path / "ppo" / "checkpoints" / "step-0" / "model.zip").policy.state_dict()
    bc = PPO.load(policies["bc"] / "model.zip").policy.state_dict()
    assert all(torch.equal(start[k], bc[k]) for k in bc)
    steps = [row["step"] for row in result.curve]
    assert steps[0] == 0 and steps == sorted(steps) and steps[-1] >= 96
    rows = list(csv.DictReader((tmp_path / "ppo" / "curve.csv").open()))
    assert len(rows) == len(steps) and "collision_rate" in rows[0]
    PPO.load(tmp_path / "ppo" / "model.zip")
    logged = (tmp_path / "ppo" / "logs" / "progress.csv").read_text().splitlines()[0]
    assert "eval/return_mean" in logged and "finetune/kl_weight" in logged
    # Checkpoints are chosen on validation seeds, so a report on the held-out seeds carries no selection bias.
    chosen_on = json.loads(
        (tmp_path / "ppo" / "checkpoints" / "step-0" / "eval" / "summary.json").read_text()
    )["seeds"]
    assert all(seed in SEED_RANGES["validation"] for seed in chosen_on)
    assert not any(seed in SEED_RANGES["eval"] for seed in chosen_on)
    # A checkpoint is a policy of its own: its card says what it acts on and where it came from.
    checkpoint_card = read_card(tmp_path / "ppo" / "checkpoints" / "step-0")
    assert checkpoint_card["network"] == read_card(policies["bc"])["network"]
    assert checkpoint_card["action_space"] == "Discrete(5)" and checkpoint_card["init"] == str(policies["bc"])
    readme = (tmp_path / "ppo" / "checkpoints" / "step-0" / "README.md").read_text()
    assert "None" not in readme and "checkpointed after 0 steps" in readme


def test_validation_drives_the_traffic_it_is_told_while_training_keeps_its_own(policies, tmp_path):
    finetune(
        _small(
            algorithm="ppo", init=policies["bc"], out=tmp_path / "ppo", total_timesteps=64, eval_density=2.0
        )
    )
    checkpoints = sorted((tmp_path / "ppo" / "checkpoints").glob("step-*"))
    assert len(checkpoints) >= 2
    for checkpoint in checkpoints:
        validated_on = json.loads((checkpoint / "eval" / "summary.json").read_text())["scenario_config"]
        assert validated_on["vehicles_density"] == 2.0
        assert read_card(checkpoint)["scenario"]["vehicles_density"] == TINY.vehicles_density
    with pytest.raises(ValueError, match="eval density is 0"):
        _small(algorithm="ppo", init=policies["bc"], eval_density=0.0)


def test_the_kept_model_is_the_best_evaluation_by_the_chosen_measure(policies, tmp_path, monkeypatch):
    import pandas as pd
    from stable_baselines3 import PPO

    import drive.finetune as module

    start = {"step": 0, "return_mean": 20.5, "collision_rate": 0.05, "score": 0.7}
    safer = {"step": 1, "return_mean": 20.0, "collision_rate": 0.0, "score": 0.8}
    faster = {"step": 2, "return_mean": 21.0, "collision_rate": 0.1, "score": 0.6}
    paced = {"step": 3, "return_mean": 20.5, "collision_rate": 0.02, "score": 0.75}
    curve = [start, safer, faster, paced]
    assert best_of(curve, "return") is faster
    assert best_of(curve, "score") is safer
    # safer scores best but drives below the start's return; paced is the best score at the start's return.
    assert best_of(curve, "score-at-start-return") is paced
    assert best_of(curve[:3], "score-at-start-return") is start
    with pytest.raises(ValueError, match="best_by"):
        _small(best_by="speed")
    with pytest.raises(ValueError, match="confirm episodes is 2: use 0 .off. or more than the 2 episodes"):
        _small(confirm_episodes=2)

    # Training keeps the best evaluation; a run killed in its confirmation resumes it where it stopped.
    real_row, confirmed_steps, killing = module.validation_row, [], [True]

    def killed_after_one_confirmation(scenario, checkpoint, *, report="eval", **kwargs):
        if report == "confirm":
            if killing[0] and confirmed_steps:
                raise RuntimeError("killed")
            confirmed_steps.append(checkpoint.name)
        return real_row(scenario, checkpoint, report=report, **kwargs)

    def weights(policy: Path) -> dict:
        return PPO.load(policy / "model.zip").policy.state_dict()

    monkeypatch.setattr(module, "validation_row", killed_after_one_confirmation)
    out = tmp_path / "ppo"
    config = _small(init=policies["bc"], out=out, best_by="score", learning_rate=1e-2, confirm_episodes=4)
    with pytest.raises(RuntimeError, match="killed"):
        finetune(config)
    state = json.loads((out / "finetune-state.json").read_text())
    assert state["best"] == best_of(state["curve"], "score") and len(state["confirmed"]) == 1
    kept, at_step = weights(out / "best"), weights(out / "checkpoints" / f"step-{state['best']['step']}")
    assert all(torch.equal(kept[k], at_step[k]) for k in kept)
    killing[0] = False
    confirmed_steps.clear()
    result = finetune(config)
    # Only the checkpoints the killed run had not confirmed are driven, and the rule chooses from all of them.
    assert confirmed_steps == [f"step-{row['step']}" for row in result.curve[1:]]
    assert [row["step"] for row in result.confirmed] == [row["step"] for row in result.curve]
    assert result.best == best_of(result.confirmed, "score")
    assert json.loads((out / "model_card.json").read_text())["best"] == result.best
    kept, at_step = weights(out), weights(out / "checkpoints" / f"step-{result.best['step']}")
    assert all(torch.equal(kept[k], at_step[k]) for k in kept)
    assert len(list(csv.DictReader((out / "confirmed.csv").open()))) == len(result.curve)
    assert "on 4 validation episodes" in (out / "README.md").read_text()
    # Confirmation drives the evaluation's own first seeds again, and as many after them.
    for checkpoint in (out / "checkpoints").glob("step-*"):
        first = pd.read_csv(checkpoint / "eval" / "episodes.csv")
        again = pd.read_csv(checkpoint / "confirm" / "episodes.csv")
        assert len(again) == 4 and again["seed"].tolist()[:2] == first["seed"].tolist()
        assert again["return"].tolist()[:2] == first["return"].tolist()
    # A resume under the other measure is refused, naming the setting that differs.
    with pytest.raises(ValueError, match='best_by "score" there, "return" here'):
        finetune(dataclasses.replace(config, best_by="return"))


def test_rl_episodes_come_from_the_rl_seeds_and_a_resumed_run_takes_new_ones(policies, tmp_path, monkeypatch):
    import drive.finetune as module

    seeds: list[int] = []
    real_make_env, real_evaluate_now = module.make_env, module._evaluate_now

    def recording_make_env(*args, **kwargs):
        env = real_make_env(*args, **kwargs)
        reset = env.reset

        def seeded_reset(*, seed=None, options=None):
            if seed is not None:
                seeds.append(seed)
            return reset(seed=seed, options=options)

        env.reset = seeded_reset
        return env

    def killed_after_step_64(config, model, *rest):
        real_evaluate_now(config, model, *rest)
        if model.num_timesteps >= 64:
            raise RuntimeError("killed")  # as if killed right after this checkpoint was written

    monkeypatch.setattr(module, "make_env", recording_make_env)
    monkeypatch.setattr(module, "_evaluate_now", killed_after_step_64)
    # On the exact core, whose envs SB3 builds and reseeds one by one (the batched core trains alike, tested).
    config = _small(
        algorithm="ppo", init=policies["bc"], out=tmp_path / "ppo", scenario=TINY.replace(sim="fast")
    )
    with pytest.raises(RuntimeError, match="killed"):
        finetune(config)
    before = list(seeds)
    monkeypatch.setattr(module, "_evaluate_now", real_evaluate_now)
    result = finetune(config)
    after = seeds[len(before) :]
    assert before and after and all(seed in SEED_RANGES["rl"] for seed in before + after), (before, after)
    assert after[0] not in before  # the resumed run drives new episodes, not the run's first ones again
    steps = [row["step"] for row in result.curve]
    assert steps[:2] == [0, 64] and steps == sorted(set(steps)) and steps[-1] >= 96


def test_critic_warmup_freezes_only_the_actor(policies):
    from stable_baselines3 import PPO

    model = PPO.load(policies["bc"] / "model.zip")
    _set_actor_frozen(model, "ppo", True)
    frozen = {name for name, p in model.policy.named_parameters() if not p.requires_grad}
    assert any("action_net" in n for n in frozen) and not any("value_net" in n for n in frozen)
    _set_actor_frozen(model, "ppo", False)
    assert all(p.requires_grad for p in model.policy.parameters())


def test_sac_starts_from_the_bc_actor_with_demonstrations(policies, tmp_path):
    from stable_baselines3 import SAC

    out = tmp_path / "sac"
    finetune(_small_sac(policies, out))
    start = SAC.load(out / "checkpoints" / "step-0" / "model.zip").actor.state_dict()
    bc = SAC.load(policies["sac-bc"] / "model.zip").actor.state_dict()
    assert all(torch.equal(start[k], bc[k]) for k in bc)
    SAC.load(out / "model.zip")
    # After the warm-up the actor moves, and the BC pull toward the pretrained actor with it.
    logged = list(csv.DictReader((out / "logs" / "progress.csv").open()))
    assert any(row.get("finetune/bc_loss") not in (None, "") for row in logged)


def test_layer_norm_critics_train_save_and_open_with_sac_load(policies, tmp_path):
    out = tmp_path / "sac-ln"
    finetune(_small_sac(policies, out, critic_layer_norm=True))
    # Each Q network, and its target, has a LayerNorm after each hidden layer; the actor has none. SAC.load, in a
    # fresh process that imports nothing of drive's first, opens the kept model and the checkpoints alike.
    script = (
        "import sys, torch; from stable_baselines3 import SAC\n"
        "for zip_path in sys.argv[1:]:\n"
        "    policy = SAC.load(zip_path).policy\n"
        "    count = lambda net: sum(isinstance(m, torch.nn.LayerNorm) for m in net.modules())\n"
        "    print(count(policy.critic.qf0), count(policy.critic.qf1), count(policy.critic_target.qf1), "
        "count(policy.actor))\n"
    )
    zips = [out / "model.zip", out / "checkpoints" / "step-64" / "model.zip"]
    opened = subprocess.run(
        [sys.executable, "-c", script, *map(str, zips)], capture_output=True, text=True, env=ENV, check=True
    )
    assert opened.stdout.split("\n")[:2] == ["2 2 2 0", "2 2 2 0"]
    plain = load_model(policies["sac-bc"]).policy.critic.qf0
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.modules())
    with pytest.raises(ValueError, match="--critic-layer-norm normalises the Q networks of SAC and TD3; PPO"):
        FinetuneConfig(algorithm="ppo", scenario=TINY, critic_layer_norm=True)


def test_demo_buffer_mixes_at_the_fixed_ratio():
    space = gym.spaces.Box(-1, 1, (3,))
    buffer = DemoMixReplayBuffer(100, space, gym.spaces.Box(-1, 1, (2,)), device="cpu")
    buffer.demos = {
        "observations": np.ones((10, 3), np.float32),
        "next_observations": np.ones((10, 3), np.float32),
        "actions": np.zeros((10, 2), np.float32),
        "rewards": np.ones(10, np.float32),
        "dones": np.zeros(10, np.float32),
    }
    buffer.demo_ratio = 0.25
    assert float(buffer.sample(8).observations.mean()) == 1.0  # no online data yet: all demonstrations
    for _ in range(5):
        buffer.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    batch = buffer.sample(16)
    assert batch.observations.shape == (16, 3) and float(batch.observations.mean()) == 0.25
    pickle.loads(pickle.dumps(buffer))  # checkpoints save the buffer


def test_a_discrete_policy_into_sac_names_both(policies, tmp_path):
    result = _drive(
        "finetune",
        "sac",
        "--init",
        str(policies["bc"]),
        "--action",
        "continuous",
        "--duration",
        "6",
        "--out",
        str(tmp_path / "x"),
    )
    assert result.returncode == 2, result.stderr
    assert "PPO policy" in result.stderr and "Discrete" in result.stderr and "Box" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_missing_demo_dataset_names_where_it_was_looked_for(policies, tmp_path):
    # Cards record the dataset path as given at training time; from another folder it may not resolve.
    moved = tmp_path / "sac-bc"
    shutil.copytree(policies["sac-bc"], moved)
    card = json.loads((moved / "model_card.json").read_text())
    card["dataset"]["path"] = "datasets/not-here"
    (moved / "model_card.json").write_text(json.dumps(card))
    result = _drive(
        "finetune",
        "sac",
        "--init",
        str(moved),
        "--action",
        "continuous",
        "--duration",
        "6",
        "--out",
        str(tmp_path / "x"),
    )
    assert result.returncode == 2, result.stderr
    assert "datasets/not-here" in result.stderr and "--demo-dataset" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_loading_a_policy_leaves_the_global_generators_alone(policies):
    # SB3's load reseeds the global generators; a training run evaluating in-process must not restart its
    # random stream at each evaluation.
    def draws() -> tuple[float, float, float]:
        return random.random(), float(np.random.random()), float(torch.rand(1))

    random.seed(123), np.random.seed(123), torch.manual_seed(123)
    expected = draws()
    random.seed(123), np.random.seed(123), torch.manual_seed(123)
    load_model(policies["bc"])
    load_model(policies["sac-bc"])
    assert draws() == expected


def test_finetuning_on_the_batched_core_trains_the_same_policy(policies, tmp_path):
    """Two envs in lockstep on the batched core give PPO the episodes two exact-core processes give: the
    same weights come out, and the same curve."""
    runs = {}
    for sim in ("fast", "batch"):
        config = _small(scenario=TINY.replace(sim=sim), init=policies["bc"], out=tmp_path / sim, n_envs=2)
        finetune(config)
        runs[sim] = torch.load(_policy_weights(tmp_path / sim), weights_only=True)
    assert runs["fast"].keys() == runs["batch"].keys()
    for name, weights in runs["fast"].items():
        assert torch.equal(weights, runs["batch"][name]), name
    assert (tmp_path / "fast" / "curve.csv").read_text() == (tmp_path / "batch" / "curve.csv").read_text()


def test_crash_replay_is_a_share_on_the_batched_core_and_a_run_keeps_its_queue(policies, tmp_path):
    with pytest.raises(ValueError, match="crash replay is 1.5"):
        _small(scenario=TINY.replace(sim="batch"), crash_replay=1.5)
    with pytest.raises(ValueError, match="add --sim batch"):
        _small(scenario=TINY.replace(sim="fast"), crash_replay=0.5)
    dense = TINY.replace(sim="batch", vehicles_density=2.0)
    out = tmp_path / "replay"
    finetune(_small(scenario=dense, init=policies["bc"], out=out, n_envs=4, crash_replay=1.0))
    state = json.loads((out / "finetune-state.json").read_text())
    counts = state["crash_replay"]["counts"]
    assert state["crash_replay"]["queue"], "dense traffic crashes, so some crash waits for its replays"
    assert counts["fresh_crashed"] > 0 and counts["replayed"] > 0, counts


def test_crash_rewind_starts_replays_part_way_and_needs_crash_replay_on_kinematics(
    policies, tmp_path, monkeypatch
):
    from drive.sim.batch.vec_env import CrashReplay

    with pytest.raises(ValueError, match="crash rewind is -1"):
        _small(scenario=TINY.replace(sim="batch"), crash_replay=0.5, crash_rewind=-1)
    with pytest.raises(ValueError, match="add --crash-replay"):
        _small(scenario=TINY.replace(sim="batch"), crash_rewind=3)
    with pytest.raises(ValueError, match="image stack"):
        _small(scenario=TINY.replace(sim="batch", observation="image"), crash_replay=0.5, crash_rewind=3)
    starts, real_choose = [], CrashReplay.choose

    def recording_choose(self, *args):
        chosen = real_choose(self, *args)
        starts.extend(start for start in chosen if start is not None)
        return chosen

    monkeypatch.setattr(CrashReplay, "choose", recording_choose)
    dense = TINY.replace(sim="batch", vehicles_density=2.0)
    out = tmp_path / "rewound"
    finetune(_small(scenario=dense, init=policies["bc"], out=out, n_envs=4, crash_replay=1.0, crash_rewind=3))
    assert starts and all("part_way" in start for start in starts)


def test_train_densities_split_the_batched_envs_and_validation_keeps_the_scenarios_density(
    policies, tmp_path
):
    import drive.finetune as module

    batch = TINY.replace(sim="batch")
    with pytest.raises(ValueError, match="add --sim batch"):
        _small(scenario=TINY.replace(sim="fast"), train_densities=(1.0, 1.75))
    with pytest.raises(ValueError, match="replaces --density"):
        _small(scenario=batch.replace(vehicles_density=1.5), train_densities=(1.0, 1.75))
    with pytest.raises(ValueError, match="train densities \\[1.0, -1.0\\]"):
        _small(scenario=batch, train_densities=(1.0, -1.0))
    with pytest.raises(ValueError, match="1 envs cannot drive 2 train densities"):
        _small(scenario=batch, train_densities=(1.0, 1.75))
    config = _small(
        scenario=batch, init=policies["bc"], out=tmp_path / "mix", n_envs=4, train_densities=(1.0, 1.75)
    )
    venv = module._vec_env(config)
    assert venv.unwrapped.core.densities.tolist() == [1.0, 1.75, 1.0, 1.75]
    venv.close()
    finetune(config)
    card = read_card(tmp_path / "mix")
    assert card["training"]["train_densities"] == [1.0, 1.75]
    assert card["scenario"]["vehicles_density"] is None  # validated on the scenario's own traffic


def test_a_resumed_run_goes_on_with_the_crash_replay_it_checkpointed(policies, tmp_path, monkeypatch):
    import drive.finetune as module
    from drive.sim.batch.vec_env import CrashReplay

    real_evaluate_now, real_load = module._evaluate_now, CrashReplay.load_state_dict
    loaded: list[dict] = []

    def killed_after_step_64(config, model, *rest):
        real_evaluate_now(config, model, *rest)
        if model.num_timesteps >= 64:
            raise RuntimeError("killed")

    def recording_load(self, saved):
        loaded.append(saved)
        real_load(self, saved)

    monkeypatch.setattr(module, "_evaluate_now", killed_after_step_64)
    monkeypatch.setattr(CrashReplay, "load_state_dict", recording_load)
    dense = TINY.replace(sim="batch", vehicles_density=2.0)
    config = _small(scenario=dense, init=policies["bc"], out=tmp_path / "replay", n_envs=4, crash_replay=1.0)
    with pytest.raises(RuntimeError, match="killed"):
        finetune(config)
    checkpointed = json.loads((tmp_path / "replay" / "finetune-state.json").read_text())["crash_replay"]
    assert not loaded and checkpointed["counts"]["fresh"] > 0
    monkeypatch.setattr(module, "_evaluate_now", real_evaluate_now)
    finetune(config)
    assert loaded == [checkpointed]


def test_an_unreadable_crash_replay_in_a_run_is_one_line_and_loses_nothing(policies, tmp_path, monkeypatch):
    import drive.finetune as module
    from drive.runs import RunError

    real_evaluate_now = module._evaluate_now

    def killed_after_step_0(config, model, *rest):
        real_evaluate_now(config, model, *rest)
        raise RuntimeError("killed")

    monkeypatch.setattr(module, "_evaluate_now", killed_after_step_0)
    dense = TINY.replace(sim="batch", vehicles_density=2.0)
    config = _small(scenario=dense, init=policies["bc"], out=tmp_path / "replay", n_envs=4, crash_replay=1.0)
    with pytest.raises(RuntimeError, match="killed"):
        finetune(config)
    state_file = tmp_path / "replay" / "finetune-state.json"
    state = json.loads(state_file.read_text())
    del state["crash_replay"]["counts"]
    state_file.write_text(json.dumps(state))
    before = state_file.read_text()
    monkeypatch.setattr(module, "_evaluate_now", real_evaluate_now)
    with pytest.raises(RunError, match="crash replay is unreadable.*--overwrite"):
        finetune(config)
    assert state_file.read_text() == before


def _policy_weights(run: Path) -> Path:
    import zipfile

    with zipfile.ZipFile(run / "model.zip") as archive:
        (run / "policy.pth").write_bytes(archive.read("policy.pth"))
    return run / "policy.pth"


def test_rollout_sizes_follow_the_core_unless_given():
    batched = FinetuneConfig(scenario=TINY.replace(sim="batch"))
    assert (batched.n_envs, batched.n_steps, batched.batch_size, batched.utd_ratio) == (256, 32, 1024, None)
    exact = FinetuneConfig(scenario=TINY.replace(sim="fast"))
    assert (exact.n_envs, exact.n_steps, exact.batch_size) == (2, 256, 64)
    sac = FinetuneConfig(algorithm="sac", scenario=TINY.replace(sim="batch", action="continuous"))
    assert (sac.n_envs, sac.batch_size, sac.utd_ratio, sac.train_schedule) == (16, 256, 1 / 16, (1, 1))
    given = FinetuneConfig(scenario=TINY.replace(sim="batch"), n_envs=8, n_steps=16, batch_size=32)
    assert (given.n_envs, given.n_steps, given.batch_size) == (8, 16, 32)
    # Below one gradient step per step of all envs, updates come every few steps instead.
    slow = FinetuneConfig(
        algorithm="sac", scenario=TINY.replace(action="continuous"), n_envs=2, utd_ratio=0.125
    )
    assert slow.train_schedule == (4, 1)
    with pytest.raises(ValueError, match="update-to-data ratio is 0"):
        FinetuneConfig(algorithm="sac", scenario=TINY.replace(action="continuous"), utd_ratio=0.0)


def test_the_pull_decays_linearly_to_its_final_weight_and_holds_there():
    config = FinetuneConfig(scenario=TINY, kl_weight=100, kl_weight_final=10, kl_decay_steps=50_000)
    assert [_kl_weight(config, step) for step in (0, 25_000, 50_000, 80_000)] == [100, 55, 10, 10]
    assert _kl_weight(dataclasses.replace(config, kl_weight_final=0.0), 80_000) == 0  # the default: to zero
    with pytest.raises(
        ValueError, match=r"final KL weight is 20: use a weight from 0 to the initial --kl-weight"
    ):
        FinetuneConfig(scenario=TINY, kl_weight=10, kl_weight_final=20)


def test_the_critic_warms_up_only_a_pretrained_actor_and_within_the_budget():
    continuous = TINY.replace(action="continuous")
    assert FinetuneConfig(algorithm="sac", scenario=continuous, init=None).critic_warmup_steps == 0
    assert FinetuneConfig(scenario=TINY, total_timesteps=100_000).critic_warmup_steps == 5_000
    assert FinetuneConfig(scenario=TINY, total_timesteps=10).critic_warmup_steps == 5
    with pytest.raises(ValueError, match="needs a pretrained actor"):
        FinetuneConfig(scenario=TINY, init=None, critic_warmup_steps=100)


def test_sac_takes_as_many_gradient_steps_as_the_update_to_data_ratio_asks(policies, tmp_path):
    from stable_baselines3 import SAC

    out = tmp_path / "sac"
    config = _small_sac(
        policies, out, scenario=TINY.replace(action="continuous", sim="batch"), n_envs=4, utd_ratio=0.5
    )
    assert config.train_schedule == (1, 2)
    finetune(config)
    model = SAC.load(out / "checkpoints" / "step-64" / "model.zip")
    # 16 steps of 4 envs, 2 gradient steps after each; the checkpoint comes before the last step's update.
    assert model.num_timesteps == 64 and model._n_updates == 15 * 2


def _networks_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def _greedy_agreement(model, dataset: Path) -> float:
    from drive.dataset import load_demonstrations

    demos = load_demonstrations(dataset)
    actions, _ = model.predict(demos.observations, deterministic=True)
    return float((actions == demos.actions).mean())


def test_dqfd_pretrains_on_the_demonstrations_then_fine_tunes_with_them_in_the_replay(policies, tmp_path):
    from stable_baselines3 import DQN

    out = tmp_path / "dqfd"
    config = _small(
        algorithm="dqn",
        init=None,
        demo_dataset=policies["rule"],
        out=out,
        critic_warmup_steps=None,
        pretrain_steps=400,
        network="mlp",
    )
    assert config.pretrained_start and config.exploration == 0.02
    result = finetune(config)
    start = DQN.load(out / "checkpoints" / "step-0" / "model.zip", device="cpu")
    # Pretraining alone made a driver of the demonstrations: greedy in its Q-values it takes the expert's
    # actions (a fresh network agrees with them by chance: under half the frames hold the majority label).
    fresh = new_model(TINY, "dqn", make_env(TINY), seed=0, network="mlp", for_bc=True)
    assert _greedy_agreement(start, policies["rule"]) > 0.8 > _greedy_agreement(fresh, policies["rule"])
    assert _networks_equal(start.q_net, start.q_net_target)  # synced after pretraining
    assert [row["step"] for row in result.curve][:2] == [0, 64]
    logged = list(csv.DictReader((out / "logs" / "progress.csv").open()))
    assert all(logged[-1].get(key) not in (None, "") for key in ("train/margin_loss", "train/n_step_loss"))
    card = json.loads((out / "model_card.json").read_text())
    assert card["algorithm"] == "dqn" and card["dataset"]["frames"] > 0  # what DQfD learned from
    DQN.load(out / "model.zip")


def test_dqn_from_scratch_explores_from_epsilon_one_without_demonstrations(policies, tmp_path):
    config = _small(
        algorithm="dqn", init=None, demo_ratio=0.0, out=tmp_path / "dqn", critic_warmup_steps=None
    )
    assert (config.pretrain_steps, config.pretrained_start, config.exploration) == (0, False, 0.05)
    finetune(config)
    from stable_baselines3 import DQN

    model = DQN.load(tmp_path / "dqn" / "checkpoints" / "step-64" / "model.zip")
    assert model.exploration_initial_eps == 1.0 and model.learning_starts == 1_000


def test_td3_bc_keeps_the_bc_actor_through_the_warmup_then_learns_toward_the_demonstrations(
    policies, tmp_path
):
    from stable_baselines3 import TD3

    out = tmp_path / "td3"
    finetune(
        _small(
            algorithm="td3",
            scenario=TINY.replace(action="continuous"),
            init=policies["td3-bc"],
            demo_dataset=policies["pursuit"],
            out=out,
            utd_ratio=1.0,
        )
    )
    bc = TD3.load(policies["td3-bc"] / "model.zip", device="cpu")
    start = TD3.load(out / "checkpoints" / "step-0" / "model.zip", device="cpu")
    assert _networks_equal(start.actor, bc.actor) and _networks_equal(start.actor_target, bc.actor)
    after = TD3.load(out / "checkpoints" / "step-64" / "model.zip", device="cpu")
    assert not _networks_equal(after.actor, bc.actor)  # it moved once the 32 warm-up steps were over
    logged = list(csv.DictReader((out / "logs" / "progress.csv").open()))
    bc_losses = [float(row["train/bc_loss"]) for row in logged if row.get("train/bc_loss")]
    assert bc_losses and all(np.isfinite(bc_losses))


def test_a_resumed_dqfd_run_keeps_its_demonstration_losses(policies, tmp_path, monkeypatch):
    import drive.finetune as module

    real_evaluate_now = module._evaluate_now

    def killed_after_step_64(config, model, *rest):
        real_evaluate_now(config, model, *rest)
        if model.num_timesteps >= 64:
            raise RuntimeError("killed")

    config = _small(
        algorithm="dqn",
        init=None,
        demo_dataset=policies["rule"],
        out=tmp_path / "dqfd",
        critic_warmup_steps=None,
        pretrain_steps=50,
        total_timesteps=160,
        network="mlp",
    )
    monkeypatch.setattr(module, "_evaluate_now", killed_after_step_64)
    with pytest.raises(RuntimeError, match="killed"):
        finetune(config)
    monkeypatch.setattr(module, "_evaluate_now", real_evaluate_now)
    trained_as = []
    dqfd = module.TRAINING_CLASSES["dqn"]()
    real_train = dqfd.train

    def recording_train(self, gradient_steps, batch_size=100):
        trained_as.append(type(self).__name__)
        return real_train(self, gradient_steps, batch_size)

    def no_second_pretraining(*args, **kwargs):
        raise AssertionError("a resumed run pretrained again")

    monkeypatch.setattr(dqfd, "train", recording_train)
    monkeypatch.setattr(module, "pretrain_dqfd", no_second_pretraining)
    result = finetune(config)
    # Resumed from its checkpoint, not pretrained again, and still trained with DQfD's losses.
    assert trained_as and set(trained_as) == {"DQfD"}
    assert [row["step"] for row in result.curve][:2] == [0, 64] and result.curve[-1]["step"] >= 160


def test_value_based_settings_that_do_not_apply_are_refused():
    continuous = TINY.replace(action="continuous")
    with pytest.raises(ValueError, match="pass --pretrain-steps .* instead of --critic-warmup"):
        FinetuneConfig(algorithm="dqn", scenario=TINY, critic_warmup_steps=100)
    with pytest.raises(ValueError, match="--pretrain-steps is DQfD's"):
        FinetuneConfig(algorithm="td3", scenario=continuous, pretrain_steps=100)
    with pytest.raises(ValueError, match="exploration is 2"):
        FinetuneConfig(algorithm="dqn", scenario=TINY, exploration=2.0)
    with pytest.raises(ValueError, match="pretraining learning rate is 0"):
        FinetuneConfig(algorithm="dqn", scenario=TINY, pretrain_learning_rate=0.0)
    with pytest.raises(ValueError, match="pretrain steps is -1"):
        FinetuneConfig(algorithm="dqn", scenario=TINY, pretrain_steps=-1)
    assert FinetuneConfig(algorithm="td3", scenario=continuous).critic_warmup_steps == 5_000
    assert FinetuneConfig(algorithm="dqn", scenario=TINY, init=None).pretrain_steps == 5_000


def test_discrete_demonstrations_for_td3_name_both_spaces_and_write_nothing(policies, tmp_path):
    result = _drive(
        "finetune",
        "td3",
        "--init",
        str(policies["td3-bc"]),
        "--demo-dataset",
        str(policies["rule"]),
        "--duration",
        "6",
        "--out",
        str(tmp_path / "x"),
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "holds discrete (meta-action) actions but TD3 acts on Box(-1.0, 1.0, (2,)" in result.stderr
    assert not (tmp_path / "x").exists()


def test_only_dqfd_may_leave_out_init(policies, tmp_path):
    for args in (
        ("ppo",),
        ("td3", "--action", "continuous", "--demo-dataset", str(policies["rule"])),
        ("dqn",),
    ):
        result = _drive("finetune", *args, "--duration", "6", "--out", str(tmp_path / "x"))
        assert result.returncode == 2 and "--init is required" in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
    dqfd = _drive(
        "finetune", "dqn", "--demo-dataset", str(policies["rule"]), "--duration", "6", "--network", "mlp",
        "--timesteps", "64", "--envs", "2", "--eval-every", "64", "--eval-episodes", "1", "--pretrain-steps", "10",
        "--no-progress", "--out", str(tmp_path / "dqfd"),
    )  # fmt: skip
    assert dqfd.returncode == 0, dqfd.stderr
    card = json.loads((tmp_path / "dqfd" / "model_card.json").read_text())
    assert card["init"] is None and card["dataset"]["frames"] > 0


def test_the_score_reward_pays_the_training_envs_and_the_demonstrations(policies):
    import drive.finetune as module
    from drive.dataset import load_demonstrations
    from drive.rewards import ScoreReward, score_rewards_of

    config = _small(algorithm="sac", scenario=TINY.replace(action="continuous"), init=policies["sac-bc"])
    scored = dataclasses.replace(config, reward="score")
    venv = module._vec_env(scored)
    first = venv.reset()
    expected = ScoreReward(scored.scenario, 1)
    expected.begin(np.array([0]), first)
    observations, rewards, _, _ = venv.step(np.zeros((1, 2), dtype=np.float32))
    assert rewards[0] == pytest.approx(expected.step(observations, np.array([False]))[0])
    # The replayed demonstrations are paid the same reward; highway-env's stays the default.
    recorded, _ = module._demonstrations(config, venv.action_space)
    relabelled, _ = module._demonstrations(scored, venv.action_space)
    demos = load_demonstrations(policies["pursuit"])
    episode = demos.episode_index
    rows = np.concatenate(
        [np.flatnonzero(episode[1:] == episode[:-1]), np.flatnonzero(demos.crashed & demos.dones)]
    )
    np.testing.assert_array_equal(relabelled["rewards"], score_rewards_of(demos, scored.scenario)[rows])
    np.testing.assert_array_equal(recorded["rewards"], demos.rewards[rows].astype(np.float32))
    assert not np.allclose(recorded["rewards"], relabelled["rewards"])


def test_rechoose_chain_chooses_among_both_stages_by_the_first_start(tmp_path):
    """`tools/rechoose_checkpoint.py --chain` pools a run continued from another run's checkpoint into one curve,
    steps counted from the first run's start, and keeps a later checkpoint that beats only the first start; it
    reads finished validation reports again rather than driving; it refuses a run that did not continue the one
    before."""
    figures = {  # (return, score) per checkpoint step
        "first": {0: (20.0, 0.80), 100: (19.0, 0.99), 200: (21.0, 0.80)},
        "second": {0: (21.0, 0.80), 50: (21.0, 0.85), 100: (20.5, 0.95)},
        "stray": {0: (21.0, 0.80), 50: (21.0, 0.90)},
    }
    inits = {"first": None, "second": "first/checkpoints/step-200", "stray": "first/checkpoints/step-150"}
    out = tmp_path / "rechosen"
    for name, rows in figures.items():
        run = tmp_path / name
        run.mkdir()
        curve = [
            {"step": s, "return_mean": r, "score": c, "collision_rate": 0.0} for s, (r, c) in rows.items()
        ]
        config = {"n_eval_episodes": 2, "best_by": "score-at-start-return", "init": inits[name]}
        if inits[name]:
            config["init"] = str(tmp_path / inits[name])
        state = {"config": config, "curve": curve, "best": curve[0]}
        (run / "finetune-state.json").write_text(json.dumps(state))
        labels = [f"step-{s}" for s in rows]
        summary = {
            "seeds": [8000002, 8000004],
            "policy_specs": {label: f"{label}={run / 'checkpoints' / label}" for label in labels},
            "policies": {f"step-{row['step']}": row for row in curve},
        }
        (out / name).mkdir(parents=True)
        (out / name / "summary.json").write_text(json.dumps(summary))
    tool = [sys.executable, str(Path(__file__).parents[1] / "tools" / "rechoose_checkpoint.py")]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    first, second = str(tmp_path / "first"), str(tmp_path / "second")
    args = ["--chain", "--episodes", "3", "--out", str(out)]
    chained = subprocess.run([*tool, first, second, *args], capture_output=True, text=True, env=env)
    assert chained.returncode == 0, chained.stderr
    second_alone, chain = chained.stdout.split("\nsecond: ")[1].split("\nfirst then second: ")
    assert "     50  return   21.00  score 0.850  collisions 0.00%  <- chosen" in second_alone
    assert "    300  second  return   20.50  score 0.950  collisions 0.00%  <- chosen" in chain
    assert "    200  second" not in chain  # the second run's start is the first run's step 200, listed once
    assert f"chosen checkpoint: {tmp_path / 'second' / 'checkpoints' / 'step-100'}" in chain
    stray = subprocess.run(
        [*tool, first, str(tmp_path / "stray"), *args], capture_output=True, text=True, env=env
    )
    assert stray.returncode == 2 and "not a checkpoint of" in stray.stderr, stray.stderr
    (out / "stray" / "summary.json").write_text("{not json")
    corrupt = subprocess.run([*tool, str(tmp_path / "stray"), *args], capture_output=True, text=True, env=env)
    assert corrupt.returncode == 2 and "unreadable" in corrupt.stderr and "--overwrite" in corrupt.stderr
    assert (out / "stray" / "summary.json").read_text() == "{not json"  # refused, not replaced


def test_average_checkpoints_writes_the_mean_of_their_weights_and_refuses_other_networks_in_one_line(
    tmp_path,
):
    """`tools/average_checkpoints.py`: the mean of two policies' weights, opened by `PPO.load`; policies of
    different networks, or an --out that holds a policy, are refused with one line and nothing written."""
    from stable_baselines3 import PPO

    from drive.policies import model_card, save_policy

    env = make_env(TINY)
    for name, seed, network in (("a", 0, "mlp"), ("b", 1, "mlp"), ("other", 0, "attention")):
        model = new_model(TINY, "ppo", env, seed=seed, network=network)
        save_policy(model, tmp_path / name, model_card("finetune-checkpoint", model, TINY, "ppo", network))
    tool = [sys.executable, str(Path(__file__).parents[1] / "tools" / "average_checkpoints.py")]
    env_vars = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}

    def run(*args: Path | str) -> subprocess.CompletedProcess:
        return subprocess.run([*tool, *map(str, args)], capture_output=True, text=True, env=env_vars)

    done = run(tmp_path / "a", tmp_path / "b", "--out", tmp_path / "mean")
    assert done.returncode == 0, done.stderr
    weights = [PPO.load(tmp_path / name / "model.zip").policy.state_dict() for name in ("a", "b", "mean")]
    for key, mean in weights[2].items():
        if mean.is_floating_point():
            assert torch.allclose(mean, (weights[0][key] + weights[1][key]) / 2), key
    assert read_card(tmp_path / "mean")["averaged"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    for args, message in (
        ((tmp_path / "a", tmp_path / "other", "--out", tmp_path / "bad"), "different networks"),
        ((tmp_path / "a", tmp_path / "missing", "--out", tmp_path / "bad"), "no policy at"),
        ((tmp_path / "a", tmp_path / "b", "--out", tmp_path / "mean"), "already holds a policy"),
    ):
        refused = run(*args)
        last = refused.stderr.strip().splitlines()[-1]
        assert refused.returncode == 2 and message in last and "Traceback" not in refused.stderr, (
            refused.stderr
        )
    assert not (tmp_path / "bad").exists()
