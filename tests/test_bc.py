"""Behavioural cloning: SB3 policies that PPO.load / SAC.load open, determinism, resume, bad input."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drive.bc import BCConfig, FitConfig, check_demonstrations, fit_policy, train_bc
from drive.collect import CollectConfig, collect
from drive.dataset import DatasetError, load_demonstrations
from drive.envs import ScenarioConfig, make_env
from drive.policies import PolicyError, new_model

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
QUICK = FitConfig(n_epochs=3, batch_size=64, patience=3)


def _dataset(root: Path, name: str, scenario: ScenarioConfig, expert: str, n: int = 6) -> Path:
    out = root / name
    collect(CollectConfig(scenario=scenario, expert=expert, n_episodes=n, out=out, progress=False))
    return out


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, request):
    root = tmp_path_factory.mktemp("bc-data")
    tiny = ScenarioConfig(name="highway-fast", duration_s=8)
    return {
        "discrete": _dataset(root, "rule", tiny, "rule"),
        "continuous": _dataset(root, "pursuit", tiny.replace(action="continuous"), "pursuit", n=4),
        "image": _dataset(root, "image", tiny.replace(observation="image", duration_s=4), "idle", n=3),
    }


def _weights(path: Path, algorithm: str = "ppo"):
    from stable_baselines3 import PPO, SAC

    model = (PPO if algorithm == "ppo" else SAC).load(path / "model.zip", device="cpu")
    network = model.policy
    return model, {k: v.clone() for k, v in network.state_dict().items()}


def test_bc_trains_a_ppo_policy_that_ppo_load_opens(datasets, tmp_path):
    result = train_bc(BCConfig(dataset=datasets["discrete"], out=tmp_path / "bc", fit=QUICK, progress=False))
    model, _ = _weights(result.out)
    env = make_env(ScenarioConfig(name="highway-fast", duration_s=8))
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    card = json.loads((result.out / "model_card.json").read_text())
    assert (
        card["algorithm"] == "ppo"
        and card["dataset"]["episodes"] == 6
        and card["scenario"]["name"] == "highway-fast"
    )
    assert card["training"]["epochs_run"] == 3 and len(card["history"]) == 3
    assert (result.out / "logs" / "progress.csv").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in (result.out / "logs").iterdir())
    assert "bc/val_loss" in (result.out / "logs" / "progress.csv").read_text().splitlines()[0]
    # A Hugging Face model card beside drive's: Hub metadata, and how to open the model.
    from huggingface_hub import ModelCard

    hub = ModelCard.load(result.out / "README.md")
    assert hub.data.library_name == "stable-baselines3" and "bc" in hub.data.tags
    assert 'PPO.load("model.zip")' in hub.text and "6 episodes" in hub.text


def test_bc_is_deterministic_for_a_seed(datasets, tmp_path):
    a = train_bc(BCConfig(dataset=datasets["discrete"], out=tmp_path / "a", fit=QUICK, progress=False))
    b = train_bc(BCConfig(dataset=datasets["discrete"], out=tmp_path / "b", fit=QUICK, progress=False))
    _, wa = _weights(a.out)
    _, wb = _weights(b.out)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = train_bc(
        BCConfig(
            dataset=datasets["discrete"],
            out=tmp_path / "c",
            fit=FitConfig(n_epochs=3, batch_size=64, seed=1),
            progress=False,
        )
    )
    _, wc = _weights(c.out)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_device_auto_trains_where_a_gpu_is_and_on_the_cpu_the_cpus_policy(datasets, tmp_path):
    from drive.policies import resolve_device

    gpu = torch.cuda.is_available()
    assert resolve_device("auto") == ("cuda" if gpu else "cpu")
    with pytest.raises(PolicyError, match="use auto, cpu or cuda"):
        resolve_device("tpu")
    if not gpu:
        with pytest.raises(PolicyError, match="no CUDA GPU"):
            BCConfig(dataset=datasets["discrete"], device="cuda")
    runs = {}
    for device in ("cpu", "auto"):
        result = train_bc(
            BCConfig(
                dataset=datasets["discrete"], out=tmp_path / device, fit=QUICK, device=device, progress=False
            )
        )
        runs[device] = _weights(result.out)[1]
        card = json.loads((result.out / "model_card.json").read_text())
        assert card["device"].startswith("cuda" if device == "auto" and gpu else "cpu")
    if not gpu:  # auto is the CPU here, and gives the CPU's policy bit for bit
        assert all(torch.equal(runs["cpu"][k], runs["auto"][k]) for k in runs["cpu"])


def _fit_rule_data(dataset: Path, config: FitConfig, checkpoint: Path | None = None):
    """A fresh PPO policy (seed 0) fitted to `dataset` in this process; returns it and the fit's result."""
    from stable_baselines3.common.logger import Logger

    demos = load_demonstrations(dataset)
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    model = new_model(scenario, "ppo", make_env(scenario), seed=0)
    result = fit_policy(
        model,
        "ppo",
        demos.observations,
        demos.actions,
        demos.episode_index,
        config,
        sb3_logger=Logger(None, []),
        checkpoint=checkpoint,
        progress=False,
    )
    return model, result


def test_a_resumed_fit_equals_an_uninterrupted_one(datasets, tmp_path):
    def fit(n_epochs: int, checkpoint: Path | None):
        config = FitConfig(n_epochs=n_epochs, batch_size=64, patience=10)
        return _fit_rule_data(datasets["discrete"], config, checkpoint)[0]

    straight = fit(4, None)
    checkpoint = tmp_path / "ckpt.pt"
    fit(2, checkpoint)  # "interrupted" after two epochs
    resumed = fit(4, checkpoint)
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_stall_divides_the_learning_rate_and_training_goes_on(datasets, tmp_path):
    def fit(n_epochs: int, lr_drops: int, checkpoint: Path | None = None):
        config = FitConfig(n_epochs=n_epochs, batch_size=16, patience=1, lr_drops=lr_drops)
        return _fit_rule_data(datasets["discrete"], config, checkpoint)

    _, plain = fit(200, lr_drops=0)
    model, dropped = fit(200, lr_drops=2)
    rates = [row["lr"] for row in dropped.history]
    assert sorted(set(rates), reverse=True) == pytest.approx([1e-3, 1e-4, 1e-5])
    assert rates == sorted(rates, reverse=True)
    assert dropped.epochs < 200 and dropped.best_val_loss <= plain.best_val_loss
    # Up to the first stall it is the run without drops, which stops there.
    for before, alone in zip(dropped.history[: plain.epochs], plain.history, strict=True):
        assert before == pytest.approx(alone, rel=1e-5)
    assert rates[plain.epochs] == pytest.approx(1e-4)
    # Interrupted exactly at a stall, the resumed run drops the rate as the uninterrupted one did.
    checkpoint = tmp_path / "ckpt.pt"
    fit(plain.epochs, lr_drops=2, checkpoint=checkpoint)
    saved = torch.load(checkpoint, weights_only=False)
    del saved["state"]["lr_drops"]  # as a checkpoint from before the drops counted them, none made yet
    torch.save(saved, checkpoint)
    resumed, _ = fit(200, lr_drops=2, checkpoint=checkpoint)
    a, b = model.policy.state_dict(), resumed.policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_bc_for_sac_trains_the_actor_that_sac_load_opens(datasets, tmp_path):
    result = train_bc(
        BCConfig(
            dataset=datasets["continuous"], out=tmp_path / "sac", algorithm="sac", fit=QUICK, progress=False
        )
    )
    model, _ = _weights(result.out, "sac")
    env = make_env(ScenarioConfig(name="highway-fast", duration_s=8, action="continuous"))
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    assert result.fit.val_action_mse is not None
    assert 'SAC.load("model.zip")' in (result.out / "README.md").read_text()


@pytest.mark.parametrize("algorithm", ["dqn", "td3"])
def test_bc_for_the_value_based_algorithms_fits_what_their_load_opens(datasets, tmp_path, algorithm):
    """DQN's Q network by DQfD's margin loss, TD3's deterministic actor by its squared action error; each saved
    with its target network equal to it, as fine-tuning starts."""
    from stable_baselines3 import DQN, TD3

    kind = "discrete" if algorithm == "dqn" else "continuous"
    fit = FitConfig(n_epochs=60, batch_size=8, patience=60)
    result = train_bc(
        BCConfig(
            dataset=datasets[kind],
            out=tmp_path / algorithm,
            algorithm=algorithm,
            network="mlp",  # fits these few frames in fewer steps than attention
            fit=fit,
            progress=False,
        )
    )
    model = (DQN if algorithm == "dqn" else TD3).load(result.out / "model.zip", device="cpu")
    network, target = (
        (model.q_net, model.q_net_target) if algorithm == "dqn" else (model.actor, model.actor_target)
    )
    assert all(torch.equal(a, b) for a, b in zip(network.state_dict().values(), target.state_dict().values()))
    demos = load_demonstrations(datasets[kind])
    actions, _ = model.predict(demos.observations[:4], deterministic=True)
    assert actions.shape == demos.actions[:4].shape
    fitted = result.fit.history[-1]
    if algorithm == "dqn":
        # Greedy in its Q-values, it takes the expert's actions on the frames it is fitted to (a network that
        # learned nothing takes the majority action at best: the labels are not all one action).
        majority = np.bincount(demos.actions).max() / len(demos.actions)
        assert fitted["train_accuracy"] > max(0.8, majority) and result.fit.val_accuracy is not None
    else:
        assert fitted["train_action_mse"] < 0.01 and result.fit.val_action_mse is not None
    assert f'{algorithm.upper()}.load("model.zip")' in (result.out / "README.md").read_text()


def test_an_ensemble_policy_fits_the_mean_of_members_fitted_on_one_split(datasets, tmp_path):
    """--ensemble 2: members from seeds 0 and 1, both on seed 0's split, then the policy, from seed 2's start on
    the same split, fitted to their mean action probabilities; member 0 is the plain fit of seed 0."""
    from stable_baselines3.common.logger import Logger

    from drive.bc import action_probabilities

    result = train_bc(
        BCConfig(dataset=datasets["discrete"], out=tmp_path / "ens", ensemble=2, fit=QUICK, progress=False)
    )
    plain = train_bc(
        BCConfig(dataset=datasets["discrete"], out=tmp_path / "plain", ensemble=1, fit=QUICK, progress=False)
    )
    members = json.loads((result.out / "model_card.json").read_text())["training"]["ensemble_members"]
    assert [m["seed"] for m in members] == [0, 1]
    assert members[0]["best_val_loss"] == plain.fit.best_val_loss != members[1]["best_val_loss"]
    assert sorted(p.name for p in result.out.iterdir()) == ["README.md", "bc-state.json", "logs", "model.zip",
                                                            "model_card.json"]  # fmt: skip

    demos = load_demonstrations(datasets["discrete"])
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    env = make_env(scenario)

    def fitted(seed: int, targets: np.ndarray | None = None):
        model = new_model(scenario, "ppo", env, seed=seed, for_bc=True)
        fit_policy(model, "ppo", demos.observations, demos.actions, demos.episode_index,
                   dataclasses.replace(QUICK, seed=seed), sb3_logger=Logger(None, []), progress=False,
                   targets=targets, split_seed=0)  # fmt: skip
        return model

    mean = (action_probabilities(fitted(0), demos.observations).astype(np.float64)
            + action_probabilities(fitted(1), demos.observations)) / 2  # fmt: skip
    by_hand = fitted(2, mean.astype(np.float32)).policy.state_dict()
    _, saved = _weights(result.out)
    assert all(torch.equal(saved[k], by_hand[k]) for k in saved)


def test_a_killed_ensemble_resumes_to_the_same_policy(datasets, tmp_path, monkeypatch):
    import drive.bc

    def config(out: str, resume: bool = False) -> BCConfig:
        return BCConfig(dataset=datasets["discrete"], out=tmp_path / out, ensemble=3, fit=QUICK, resume=resume,
                        progress=False)  # fmt: skip

    straight = train_bc(config("straight"))
    real, calls = drive.bc.action_probabilities, []

    def killed_after_two_members(model, observations):
        calls.append(model)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(model, observations)

    monkeypatch.setattr(drive.bc, "action_probabilities", killed_after_two_members)
    with pytest.raises(KeyboardInterrupt):
        train_bc(config("killed"))
    monkeypatch.setattr(drive.bc, "action_probabilities", real)
    assert not (tmp_path / "killed" / "model.zip").exists()
    resumed = train_bc(config("killed", resume=True))
    _, a = _weights(straight.out)
    _, b = _weights(resumed.out)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_default_ensemble_is_five_where_members_can_be_averaged_and_fit_in_minutes():
    from drive.bc import ensemble_size

    kinematics = ScenarioConfig(name="highway-fast")
    assert ensemble_size(BCConfig(), kinematics) == 5
    assert ensemble_size(BCConfig(), kinematics.replace(observation="image")) == 1
    assert ensemble_size(BCConfig(), kinematics.replace(action="continuous")) == 1
    assert ensemble_size(BCConfig(algorithm="dqn"), kinematics) == 1
    assert ensemble_size(BCConfig(teacher=Path("policies/highway-fast-dagger")), kinematics) == 1


def test_an_ensemble_needs_discrete_actions_and_no_teacher(datasets, tmp_path):
    with pytest.raises(ValueError, match="--ensemble and --teacher each give the targets to fit: pick one"):
        BCConfig(ensemble=2, teacher=Path("policies/highway-fast-dagger"))
    with pytest.raises(ValueError, match="ensemble is 0: use 1"):
        BCConfig(ensemble=0)
    with pytest.raises(
        PolicyError, match="--ensemble averages action probabilities: the dataset holds continuous"
    ):
        train_bc(
            BCConfig(
                dataset=datasets["continuous"], out=tmp_path / "c", ensemble=2, fit=QUICK, progress=False
            )
        )
    assert not (tmp_path / "c").exists()


def test_distillation_needs_a_policy_with_action_probabilities():
    with pytest.raises(ValueError, match="--teacher distils action probabilities into PPO's policy: DQN's"):
        BCConfig(algorithm="dqn", teacher=Path("policies/highway-fast-dagger"))


def test_bc_continuous_ppo_fits_the_experts_actions(datasets, tmp_path):
    fit = FitConfig(n_epochs=40, batch_size=32, patience=40)
    result = train_bc(
        BCConfig(dataset=datasets["continuous"], out=tmp_path / "ppo-cont", fit=fit, progress=False)
    )
    model, _ = _weights(result.out)
    demos = load_demonstrations(datasets["continuous"])
    scenario = ScenarioConfig.from_dict(demos.metadata["scenario"])
    untrained = new_model(scenario, "ppo", make_env(scenario), seed=0)

    def action_mse(policy) -> float:
        predicted, _ = policy.predict(demos.observations, deterministic=True)
        return float(((predicted - demos.actions) ** 2).mean())

    assert model.action_space.shape == (2,)
    assert action_mse(model) < 0.5 * action_mse(untrained), (action_mse(model), action_mse(untrained))


def test_image_bc_uses_pilotnet_and_loads(datasets, tmp_path):
    result = train_bc(
        BCConfig(
            dataset=datasets["image"],
            out=tmp_path / "img",
            fit=FitConfig(n_epochs=1, batch_size=8),
            progress=False,
        )
    )
    model, _ = _weights(result.out)
    assert type(model.policy.features_extractor).__name__ == "PilotNet"
    convs = [m for m in model.policy.features_extractor.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 5


def _synthetic_images(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Road-like frames with three 9x4-pixel cars; the label is SLOWER when one is right ahead, LANE_LEFT when
    one is right ahead and the lane to the left is drawn free, else IDLE."""
    images = np.full((n, 4, 128, 64), 100, dtype=np.uint8)
    labels = np.ones(n, dtype=np.int64)
    for i in range(n):
        ahead = rng.random() < 0.6
        cars = [(int(rng.integers(0, 119)), int(rng.integers(0, 60))) for _ in range(3)]
        cars = [(x, y) for x, y in cars if not (66 <= x <= 90 and 26 <= y <= 36)]
        if ahead:
            cars.append((int(rng.integers(70, 86)), int(rng.integers(29, 33))))
            labels[i] = 4
            if rng.random() < 0.5:  # a free left lane: a dark band where cars would be
                cars = [(x, y) for x, y in cars if not 16 <= y <= 27]
                images[i, :, :, 16:28] = 60
                labels[i] = 0
        for x, y in cars:
            images[i, :, x : x + 9, y : y + 4] = 255
    return images, labels


def test_image_policy_learns_what_the_images_show(tmp_path):
    """PilotNet's policy must fit labels that depend on the pixels (a saturating head once left it at the
    majority action whatever it saw)."""
    from stable_baselines3.common.logger import Logger

    rng = np.random.default_rng(0)
    images, labels = _synthetic_images(320, rng)
    scenario = ScenarioConfig(name="highway-fast", observation="image", duration_s=4)
    model = new_model(scenario, "ppo", make_env(scenario), seed=0)
    config = FitConfig(n_epochs=12, batch_size=32, patience=12, augment=False, val_fraction=0.25)
    fit = fit_policy(
        model,
        "ppo",
        images,
        labels,
        np.repeat(np.arange(16), 20),
        config,
        sb3_logger=Logger(None, []),
        progress=False,
    )
    majority = np.bincount(labels).max() / len(labels)
    assert fit.history[-1]["train_accuracy"] > 0.9 > majority + 0.3
    # Collapse onto one action shows as a class it never predicts: every class must be found, through the
    # predict path that drives.
    predicted, _ = model.predict(images, deterministic=True)
    recall = {a: float(np.mean(predicted[labels == a] == a)) for a in np.unique(labels)}
    assert min(recall.values()) > 0.8, recall


def _fit_mlp(scenario, env, obs, labels, episodes, config: FitConfig):
    """A fresh MLP policy fitted to the labels, quietly."""
    from stable_baselines3.common.logger import Logger

    model = new_model(scenario, "ppo", env, seed=0, network="mlp")
    fit_policy(model, "ppo", obs, labels, episodes, config, sb3_logger=Logger(None, []), progress=False)
    return model


def test_class_balance_makes_rare_actions_count(tmp_path):
    """Labels whose rare action (5%) depends on one noisy feature: balancing finds more of the rare action."""

    from drive.bc import _class_weights

    scenario = ScenarioConfig(name="highway-fast", duration_s=4)
    env = make_env(scenario)
    rng = np.random.default_rng(0)
    n = 4000
    obs = rng.uniform(-1, 1, size=(n, *env.observation_space.shape)).astype(np.float32)
    signal = obs[:, 0, 1] + rng.normal(0.0, 0.3, size=n)
    labels = np.where(signal > np.quantile(signal, 0.95), 0, 1).astype(np.int64)
    weights = _class_weights(labels, np.arange(n), 1.0).numpy()
    assert weights.mean() == pytest.approx(1.0, rel=1e-5)
    assert weights[labels == 0][0] / weights[labels == 1][0] == pytest.approx(19.0, rel=0.05)
    recalls = []
    for balance in (0.0, 1.0):
        model = _fit_mlp(
            scenario, env, obs, labels, np.repeat(np.arange(40), n // 40),
            FitConfig(n_epochs=8, patience=8, class_balance=balance, prior_correction=False),
        )  # fmt: skip
        predicted = model.predict(obs[labels == 0], deterministic=True)[0]
        recalls.append(float(np.mean(predicted == 0)))
    assert recalls[1] > recalls[0] + 0.2
    with pytest.raises(ValueError, match="class balance"):
        FitConfig(class_balance=2.0)


def test_prior_correction_keeps_the_labels_own_frequencies_under_class_balance():
    """One observation labelled 0 in a tenth of the frames and 1 in the rest: the fully balanced loss alone fits
    even odds, with the prior correction the policy's probabilities are the labels' frequencies again."""
    from stable_baselines3.common.logger import Logger

    from drive.bc import logit_shift

    scenario = ScenarioConfig(name="highway-fast", duration_s=4)
    env = make_env(scenario)
    n = 1000
    obs = np.zeros((n, *env.observation_space.shape), dtype=np.float32)
    labels = np.where(np.arange(n) % 10 == 0, 0, 1).astype(np.int64)
    probabilities = {}
    for corrected in (False, True):
        config = FitConfig(n_epochs=30, patience=30, class_balance=1.0, prior_correction=corrected)
        model = _fit_mlp(scenario, env, obs, labels, np.repeat(np.arange(20), n // 20), config)
        with torch.no_grad():
            distribution = model.policy.get_distribution(torch.as_tensor(obs[:1])).distribution
        probabilities[corrected] = distribution.probs[0, :2].numpy()
    assert probabilities[False] == pytest.approx([0.5, 0.5], abs=0.05), probabilities
    assert probabilities[True] == pytest.approx([0.1, 0.9], abs=0.03), probabilities
    # Distillation targets are fitted as they are: the class weights scale whole samples, not the target's classes.
    model = new_model(scenario, "ppo", env, seed=0, network="mlp")
    targets = np.tile(np.array([0.1, 0.9, 0.0, 0.0, 0.0], dtype=np.float32), (n, 1))
    fit_policy(model, "ppo", obs, labels, np.repeat(np.arange(20), n // 20), config, sb3_logger=Logger(None, []),
               progress=False, targets=targets)  # fmt: skip
    with torch.no_grad():
        distilled = model.policy.get_distribution(torch.as_tensor(obs[:1])).distribution.probs[0, :2].numpy()
    assert distilled == pytest.approx([0.1, 0.9], abs=0.03), distilled
    shift = logit_shift(labels, np.arange(n), FitConfig(class_balance=0.5), 5)
    assert shift == pytest.approx(0.5 * np.log([100, 900, 1, 1, 1]))
    assert logit_shift(labels, np.arange(n), FitConfig(class_balance=0.5, prior_correction=False), 5) is None
    assert logit_shift(labels, np.arange(n), FitConfig(), 5) is None


def test_correct_prior_shifts_an_old_balanced_policys_logits_once(tmp_path):
    """`tools/correct_prior.py` adds class_balance · log(label count) to a policy's logits and records it; it
    refuses a policy it has corrected already, with one line."""
    from drive.bc import logit_shift
    from drive.policies import load_model, model_card, read_card, save_policy

    scenario = ScenarioConfig(name="highway-fast", duration_s=4)
    collect(
        CollectConfig(
            scenario=scenario, expert="rule", n_episodes=4, seed=0, out=tmp_path / "d", progress=False
        )
    )
    demos = load_demonstrations(tmp_path / "d")
    model = new_model(scenario, "ppo", make_env(scenario), seed=0, network="mlp")
    save_policy(
        model,
        tmp_path / "p",
        model_card("bc", model, scenario, "ppo", "mlp", training={"class_balance": 0.5}),
    )
    tool = [
        sys.executable,
        str(Path(__file__).parents[1] / "tools" / "correct_prior.py"),
        "--dataset",
        str(tmp_path / "d"),
    ]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    done = subprocess.run([*tool, "--policy", str(tmp_path / "p"), "--out", str(tmp_path / "c")], capture_output=True,
                          text=True, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr
    obs = torch.as_tensor(demos.observations[:20])
    with torch.no_grad():
        before, after = (
            load_model(path).policy.get_distribution(obs).distribution.logits.numpy()
            for path in (tmp_path / "p", tmp_path / "c")
        )
    shift = logit_shift(demos.actions, np.arange(len(demos.actions)), FitConfig(class_balance=0.5), 5)
    # Logits are log-probabilities: the shift shows up to each row's normalising constant.
    difference = after - before - shift
    assert difference - difference[:, :1] == pytest.approx(np.zeros_like(difference), abs=1e-5)
    assert (
        read_card(tmp_path / "c")["prior_correction"]["label_counts"]
        == np.bincount(demos.actions, minlength=5).tolist()
    )
    again = subprocess.run([*tool, "--policy", str(tmp_path / "c"), "--out", str(tmp_path / "c2")], capture_output=True,
                           text=True, env=env)  # fmt: skip
    assert again.returncode == 2 and "corrected already" in again.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "c2").exists()


def test_start_weight_makes_the_first_decisions_count(tmp_path):
    """The same observations labelled one way in each episode's first 10 decisions and another way after: the
    plain fit follows the later two thirds, the start-weighted one the first third."""

    from drive.bc import _sample_weights, decision_index

    scenario = ScenarioConfig(name="highway-fast", duration_s=4)
    env = make_env(scenario)
    episodes = np.repeat(np.arange(40), 30)
    assert list(decision_index(episodes)[:32]) == [*range(30), 0, 1]
    obs = np.zeros((len(episodes), *env.observation_space.shape), dtype=np.float32)
    early = decision_index(episodes) < 10
    labels = np.where(early, 0, 1).astype(np.int64)
    weights = _sample_weights(labels, episodes, np.arange(len(labels)), FitConfig(start_weight=5.0)).numpy()
    assert weights.mean() == pytest.approx(1.0, rel=1e-5)
    assert weights[early][0] / weights[~early][0] == pytest.approx(5.0, rel=1e-5)
    marked = np.zeros(len(labels))
    marked[[3, 40]] = 1.0
    weighted = _sample_weights(
        labels, episodes, np.arange(len(labels)), FitConfig(), frame_weights=np.where(marked > 0, 20.0, 1.0)
    ).numpy()
    assert weighted.mean() == pytest.approx(1.0, rel=1e-5) and weighted[3] / weighted[4] == pytest.approx(
        20.0
    )
    predicted = []
    for start_weight in (1.0, 5.0):
        model = _fit_mlp(
            scenario, env, obs, labels, episodes, FitConfig(n_epochs=5, patience=5, start_weight=start_weight)
        )
        predicted.append(int(model.predict(obs[:1], deterministic=True)[0][0]))
    assert predicted == [1, 0]


def test_bad_input_is_named(datasets, tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "drive",
            "train",
            "bc",
            "--dataset",
            str(datasets["discrete"]),
            "--for",
            "sac",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert (
        result.returncode == 2
        and "SAC needs continuous" in result.stderr
        and len(result.stderr.strip().splitlines()) == 1
    )
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "drive",
            "train",
            "bc",
            "--dataset",
            str(tmp_path / "missing"),
            "--out",
            str(tmp_path / "y"),
        ],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert (
        result.returncode == 2 and "missing" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    )


def test_check_demonstrations_names_the_mismatch(datasets):
    demos = load_demonstrations(datasets["discrete"])
    scenario = ScenarioConfig(name="highway-fast", duration_s=8)
    env = make_env(scenario)
    check_demonstrations(demos, scenario, env, "ppo", "data")
    with pytest.raises(PolicyError, match="SAC needs continuous"):
        check_demonstrations(demos, scenario, env, "sac", "data")
    with pytest.raises(DatasetError, match="continuous"):
        check_demonstrations(
            demos,
            scenario.replace(action="continuous"),
            make_env(scenario.replace(action="continuous")),
            "ppo",
            "data",
        )
    with pytest.raises(DatasetError, match="shape"):
        check_demonstrations(
            demos,
            scenario.replace(observed_vehicles=10),
            make_env(scenario.replace(observed_vehicles=10)),
            "ppo",
            "data",
        )
    poisoned = type(demos)(**{**demos.__dict__, "observations": demos.observations.copy()})
    poisoned.observations[3, 0, 0] = np.nan
    with pytest.raises(DatasetError, match="NaN"):
        check_demonstrations(poisoned, scenario, env, "ppo", "data")
    empty = type(demos)(
        **{**demos.__dict__, "observations": demos.observations[:0], "actions": demos.actions[:0]}
    )
    with pytest.raises(DatasetError, match="no frames"):
        check_demonstrations(empty, scenario, env, "ppo", "data")


def test_training_uses_one_torch_thread_unless_told(monkeypatch):
    from drive.policies import set_training_threads

    before = torch.get_num_threads()
    try:
        monkeypatch.delenv("DRIVE_TORCH_THREADS", raising=False)
        assert set_training_threads() == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("DRIVE_TORCH_THREADS", "2")
        assert set_training_threads() == 2 and torch.get_num_threads() == 2
        monkeypatch.setenv("DRIVE_TORCH_THREADS", "many")
        with pytest.raises(PolicyError, match="DRIVE_TORCH_THREADS='many'"):
            set_training_threads()
    finally:
        torch.set_num_threads(before)


def test_sac_actor_fits_demonstrations_about_as_closely_as_ppo(tmp_path):
    # SAC's state-dependent std must not let the fit trade the mean for shrinking stds (beta-NLL).
    # Twelve episodes, so that validation holds three: on one episode (40 frames) either policy's error
    # swung by 2x from epoch to epoch, and the comparison was of noise.
    scenario = ScenarioConfig(name="highway-fast", duration_s=8, action="continuous")
    demos = _dataset(tmp_path, "pursuit", scenario, "pursuit", n=12)
    fit = FitConfig(n_epochs=25, batch_size=32, patience=25, val_fraction=0.25)
    mse = {}
    for algorithm in ("ppo", "sac"):
        config = BCConfig(
            dataset=demos, out=tmp_path / algorithm, algorithm=algorithm, fit=fit, progress=False
        )
        mse[algorithm] = train_bc(config).fit.val_action_mse
    # Measured here: 1.3x PPO's error (plain likelihood also 1.3x on this pursuit's demonstrations; on the
    # earlier pursuit's, with its gentler IDM, plain likelihood was 3.0x).
    assert mse["sac"] <= 1.5 * mse["ppo"], mse


def test_distillation_targets_are_the_teachers_view_of_the_same_world(tmp_path):
    """An image dataset's teacher targets are the kinematics teacher's probabilities on the frames a kinematics
    dataset of the same seeds holds: each episode replays exactly; and a student fits them."""
    from drive.bc import teacher_targets

    root = Path(__file__).resolve().parents[1]
    teacher = root / "policies/highway-fast-dagger"
    tiny = ScenarioConfig(name="highway-fast", duration_s=6)
    kinematics = load_demonstrations(_dataset(tmp_path, "kin", tiny, "rule", n=3))
    image_path = _dataset(
        tmp_path, "img", tiny.replace(observation="image", image_size_px=(96, 64)), "rule", n=3
    )
    images = load_demonstrations(image_path)
    targets = teacher_targets(images, ScenarioConfig.from_dict(images.metadata["scenario"]), teacher)
    model, _ = _weights(teacher)
    with torch.no_grad():
        expected = model.policy.get_distribution(torch.as_tensor(kinematics.observations)).distribution.probs
    assert targets.shape == (len(images.actions), 5)
    np.testing.assert_allclose(targets, expected.numpy(), rtol=1e-5, atol=1e-6)

    result = train_bc(BCConfig(dataset=image_path, out=tmp_path / "student", teacher=teacher, fit=QUICK,
                               progress=False))  # fmt: skip
    card = json.loads((result.out / "model_card.json").read_text())
    assert card["dataset"]["teacher"] == str(teacher) and card["network"] == "pilotnet"


def test_affordances_are_what_the_kinematics_of_the_same_world_say(tmp_path):
    """An image dataset's affordance targets are the Scene's affordances of the frames a kinematics dataset of the
    same seeds holds; a fit with them reports how well the image features read them, and resumes with its head."""
    from drive.bc import affordance_targets
    from drive.experts.scene import AFFORDANCES, Scene

    tiny = ScenarioConfig(name="highway-fast", duration_s=6)
    kinematics = load_demonstrations(_dataset(tmp_path, "kin", tiny, "rule", n=3))
    image_path = _dataset(
        tmp_path, "img", tiny.replace(observation="image", image_size_px=(96, 64)), "rule", n=3
    )
    images = load_demonstrations(image_path)
    targets = affordance_targets(images, ScenarioConfig.from_dict(images.metadata["scenario"]))
    lanes = tiny.effective_lanes_count
    expected = np.stack([Scene.from_observation(obs, lanes).affordances() for obs in kinematics.observations])
    assert targets.shape == (len(images.actions), len(AFFORDANCES))
    np.testing.assert_allclose(targets, expected, rtol=1e-6)
    assert np.ptp(targets, axis=0)[:12].max() > 0.1  # the traffic moves in these episodes

    fit = FitConfig(n_epochs=2, batch_size=32, patience=2, affordance_weight=1.0)
    result = train_bc(BCConfig(dataset=image_path, out=tmp_path / "bc", fit=fit, progress=False))
    assert all(np.isfinite(row["val_affordance_r2"]) for row in result.fit.history)
    card = json.loads((result.out / "model_card.json").read_text())
    assert card["training"]["affordance_weight"] == 1.0
    model, _ = _weights(result.out)  # a plain SB3 policy: the read-out head is not part of it
    assert not any(hook for module in model.policy.modules() for hook in module._forward_hooks.values())

    # Killed after its first epoch and resumed: the same weights as one uninterrupted run.
    from stable_baselines3.common.logger import Logger

    scenario = ScenarioConfig.from_dict(images.metadata["scenario"])
    env = make_env(scenario)

    def fitted(n_epochs: int, checkpoint: Path | None):
        model = new_model(scenario, "ppo", env, seed=0)
        fit_policy(model, "ppo", images.observations, images.actions, images.episode_index,
                   dataclasses.replace(fit, n_epochs=n_epochs), sb3_logger=Logger(None, []), checkpoint=checkpoint,
                   progress=False, affordances=targets)  # fmt: skip
        return model.policy.state_dict()

    straight = fitted(2, None)
    fitted(1, tmp_path / "ckpt.pt")
    resumed = fitted(2, tmp_path / "ckpt.pt")
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_affordances_are_refused_on_kinematics(datasets, tmp_path):
    out = tmp_path / "bc"
    done = subprocess.run(
        [sys.executable, "-m", "drive", "train", "bc", "--dataset", str(datasets["discrete"]), "--out", str(out),
         "--affordance-weight", "1", "--no-progress"],
        capture_output=True, text=True, env=ENV,
    )  # fmt: skip
    assert done.returncode != 0 and "drop --affordance-weight" in done.stderr
    assert "Traceback" not in done.stderr and not out.exists()


def test_distillation_refuses_what_it_cannot_replay(datasets, tmp_path):
    teacher = Path(__file__).resolve().parents[1] / "policies/highway-fast-dagger"

    def train(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "drive", "train", "bc", "--teacher", str(teacher), "--out", str(tmp_path / "s"),
             *args],
            capture_output=True, text=True, env=ENV,
        )  # fmt: skip

    onto_continuous = train("--dataset", str(datasets["continuous"]))
    assert onto_continuous.returncode == 2 and "discrete actions" in onto_continuous.stderr
    into_sac = train("--dataset", str(datasets["discrete"]), "--for", "sac")
    assert into_sac.returncode == 2 and "SAC's has none" in into_sac.stderr
    for result in (onto_continuous, into_sac):
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()
