from pathlib import Path

import numpy as np
import pytest

from drive.collect import CollectConfig, collect
from drive.dataset import (
    DatasetError,
    _retired,
    _staging,
    load_demonstrations,
    open_lerobot,
    read_metadata,
    recover,
    summarize,
)
from drive.envs import ScenarioConfig, make_env
from drive.experts.rule import RuleConfig


@pytest.fixture(scope="module")
def rule_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "rule"
    collect(
        CollectConfig(
            scenario=ScenarioConfig(name="highway-fast", duration_s=8),
            expert="rule",
            n_episodes=3,
            seed=10,
            out=out,
            commit_every=2,
            progress=False,
        )
    )
    return out


def test_lerobot_loads_what_drive_writes(rule_dataset):
    dataset = open_lerobot(rule_dataset)
    assert dataset.num_episodes == 3
    item = dataset[0]
    # LeRobot's layout: the ego's row in observation.state, the other 14 vehicles' in environment_state,
    # every dimension named.
    assert item["observation.state"].shape == (9,) and item["observation.environment_state"].shape == (
        14 * 9,
    )
    assert {"action", "next.reward", "next.done", "ego.speed_mps", "ego.lane", "next.crashed"} <= set(item)
    features = dataset.meta.features
    assert features["observation.state"]["names"][:2] == ["ego.presence", "ego.x"]
    names = features["observation.environment_state"]["names"]
    assert len(names) == 14 * 9 and names[0] == "vehicle_1.presence" and names[-1] == "vehicle_14.ang_off"
    meta = read_metadata(rule_dataset)
    assert meta["expert"] == "rule" and meta["seeds"] == [10, 11, 12]
    assert meta["scenario"]["name"] == "highway-fast" and "drive_version" in meta
    # The rule's thresholds for the scenario's set-points, so a dataset says which rule taught it.
    assert meta["expert_settings"]["dead_end_ttc_s"] == RuleConfig.brisk_floored().dead_end_ttc_s > 0


def test_a_lerobot_policy_trains_on_a_drive_dataset(tmp_path):
    """LeRobot's ACT, which takes the scene as observation.environment_state, trains on drive's
    demonstrations as LeRobot's own datasets feed it: action chunks through delta_timestamps."""
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.utils.feature_utils import dataset_to_policy_features

    config = _disturbed(tmp_path, "continuous", 0.0, "pursuit")
    collect(config)
    chunk = 4
    fps = open_lerobot(config.out).fps
    dataset = open_lerobot(config.out, delta_timestamps={"action": [i / fps for i in range(chunk)]})
    features = dataset_to_policy_features(dataset.meta.features)
    assert features["observation.environment_state"].type == FeatureType.ENV
    act = ACTConfig(
        input_features={k: f for k, f in features.items() if f.type != FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type == FeatureType.ACTION},
        chunk_size=chunk,
        n_action_steps=chunk,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    torch.manual_seed(0)
    policy = ACTPolicy(act)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=16, shuffle=False)))
    assert batch["action"].shape == (16, chunk, 2) and batch["observation.environment_state"].shape == (
        16,
        126,
    )
    losses = []
    for _ in range(20):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_resume_refuses_a_dataset_that_another_rule_recorded(tmp_path):
    import json

    config = CollectConfig(
        scenario=ScenarioConfig(name="highway-fast", duration_s=4),
        expert="rule",
        n_episodes=1,
        out=tmp_path / "ds",
        progress=False,
    )
    collect(config)
    meta_file = tmp_path / "ds" / "meta" / "drive.json"
    meta = json.loads(meta_file.read_text())
    meta["expert_settings"]["brake_ttc_s"] += 1.0  # as if recorded by a rule with other thresholds
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="other settings"):
        collect(CollectConfig(**{**config.__dict__, "n_episodes": 2, "resume": True}))
    meta["expert_settings"]["brake_ttc_s"] -= 1.0
    meta_file.write_text(json.dumps(meta))
    collect(CollectConfig(**{**config.__dict__, "n_episodes": 2, "resume": True}))
    assert read_metadata(tmp_path / "ds")["seeds"] == [0, 1]


def test_a_dataset_with_its_own_camera_and_set_points_resumes_only_with_them(tmp_path):
    """Settings held as lists in the metadata (an image size, cruise set-points) resume as the same settings."""
    scenario = ScenarioConfig(
        name="highway-fast",
        observation="image",
        image_size_px=(96, 64),
        target_speeds_mps=(20, 25, 30),
        duration_s=2,
    )
    config = CollectConfig(
        scenario=scenario, expert="rule", n_episodes=1, out=tmp_path / "ds", progress=False
    )
    collect(config)
    collect(CollectConfig(**{**config.__dict__, "n_episodes": 2, "resume": True}))
    assert read_metadata(tmp_path / "ds")["seeds"] == [0, 1]
    other = scenario.replace(image_size_px=(128, 64))
    with pytest.raises(DatasetError, match=r"image_size_px \[96, 64\] there, \[128, 64\] here"):
        collect(CollectConfig(**{**config.__dict__, "scenario": other, "n_episodes": 3, "resume": True}))


def test_loader_returns_observations_in_their_shape(rule_dataset):
    demos = load_demonstrations(rule_dataset)
    assert demos.observations.shape[1:] == (15, 9) and demos.observations.dtype == np.float32
    assert demos.n_episodes == 3 and list(np.unique(demos.seeds)) == [10, 11, 12]
    assert demos.dones.sum() == 3  # one ending frame per episode


def test_interrupted_swap_is_recovered(rule_dataset, tmp_path):
    import shutil

    path = tmp_path / "ds"
    shutil.copytree(rule_dataset, path)
    # Killed after retiring the old dataset, before the finished staging copy was renamed into place.
    path.rename(_retired(path))
    recover(path)
    assert load_demonstrations(path).n_episodes == 3
    # A half-written staging copy is discarded.
    _staging(path).mkdir()
    (_staging(path) / "junk").write_text("x")
    recover(path)
    assert not _staging(path).exists() and load_demonstrations(path).n_episodes == 3


def _summary_through_lerobot(path: Path) -> dict:
    demos = load_demonstrations(path)
    episodes = np.unique(demos.episode_index)
    returns = np.array([demos.rewards[demos.episode_index == e].sum() for e in episodes])
    crashed = np.array([demos.crashed[demos.episode_index == e].any() for e in episodes])
    return {
        "episodes": len(episodes),
        "frames": len(demos.actions),
        "return_mean": returns.mean(),
        "return_min": returns.min(),
        "collisions": crashed.sum(),
        "mean_speed_mps": demos.ego["speed_mps"].mean(),
        "actions": demos.actions,
    }


def test_the_summary_read_from_the_files_is_the_loaded_datasets(rule_dataset, tmp_path):
    continuous = _disturbed(tmp_path, "continuous", 0.0, "continuous")
    collect(continuous)
    for path in (rule_dataset, continuous.out):
        summary, loaded = summarize(path), _summary_through_lerobot(path)
        actions = loaded.pop("actions")
        for key, value in loaded.items():
            assert summary[key] == pytest.approx(value, rel=1e-6), key
        if actions.ndim == 1:
            assert summary["action_histogram"] == np.bincount(actions, minlength=5).tolist()
        else:
            assert np.allclose(summary["action_mean"], actions.mean(axis=0), rtol=1e-6)


def test_a_dataset_edited_by_lerobots_tools_stays_a_drive_dataset(tmp_path):
    """LeRobot's episode deletion (`lerobot-edit-dataset --operation.type delete_episodes`) writes a new
    dataset without meta/drive.json: drive reads what it keeps, loads it and resumes it."""
    from lerobot.datasets.dataset_tools import delete_episodes

    config = CollectConfig(
        scenario=ScenarioConfig(name="highway-fast", duration_s=4),
        n_episodes=3,
        out=tmp_path / "ds",
        progress=False,
    )
    collect(config)
    seeds = read_metadata(config.out)["seeds"]
    edited = tmp_path / "edited"
    delete_episodes(open_lerobot(config.out), [1], output_dir=edited, repo_id="drive/edited")
    assert not (edited / "meta" / "drive.json").exists()
    meta = read_metadata(edited)
    assert meta["seeds"] == [seeds[0], seeds[2]] and meta["expert"] == "rule"
    assert meta["scenario"] == read_metadata(config.out)["scenario"]
    demos = load_demonstrations(edited)
    assert demos.n_episodes == 2 and summarize(edited)["episodes"] == 2
    # --resume records the deleted episode's seed again, and the dataset has drive's metadata once more.
    collect(CollectConfig(**{**config.__dict__, "out": edited, "resume": True}))
    assert (
        sorted(read_metadata(edited)["seeds"]) == sorted(seeds) and (edited / "meta" / "drive.json").is_file()
    )


def test_not_a_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        read_metadata(tmp_path)


def test_image_dataset_rebuilds_frame_stacks(tmp_path):
    from drive.envs import make_env
    from drive.experts import make_expert
    from drive.rollout import run_episode

    scenario = ScenarioConfig(name="highway-fast", observation="image", duration_s=4)
    out = tmp_path / "img"
    collect(CollectConfig(scenario=scenario, expert="idle", n_episodes=1, seed=0, out=out, progress=False))
    demos = load_demonstrations(out)
    env = make_env(scenario)
    episode = run_episode(env, make_expert("idle", scenario, env, rng=np.random.default_rng(0)), seed=0)
    assert demos.observations.shape == episode.observations.shape
    assert np.array_equal(demos.observations, episode.observations)


def _disturbed(tmp_path: Path, action: str, noise: float, name: str) -> CollectConfig:
    expert = "pursuit" if action == "continuous" else "rule"
    # 20 decisions per episode either way: 5 Hz for 4 s, 1 Hz for 20 s.
    duration_s = 4 if action == "continuous" else 20
    return CollectConfig(
        scenario=ScenarioConfig(name="highway-fast", action=action, duration_s=duration_s),
        expert=expert,
        n_episodes=2,
        action_noise=noise,
        out=tmp_path / name,
        progress=False,
    )


def test_disturbed_collection_records_the_expert_labels_beside_what_was_executed(tmp_path):
    from drive.demo_replay import demo_transitions

    config = _disturbed(tmp_path, "continuous", 0.05, "noisy")
    collect(config)
    demos = load_demonstrations(config.out)
    assert (
        demos.metadata["action_noise"] == 0.05 and not demos.learner_acted.any() and (demos.rounds == 0).all()
    )
    gap = np.abs(demos.executed_actions - demos.actions)
    assert 0.01 < gap.mean() < 0.1  # noise of std 0.05, clipped to [-1, 1]
    clean = _disturbed(tmp_path, "continuous", 0.0, "clean")
    collect(clean)
    assert np.array_equal(
        load_demonstrations(clean.out).executed_actions, load_demonstrations(clean.out).actions
    )
    # SAC replays what was executed: the reward and next observation followed it, not the label.
    env = make_env(config.scenario)
    replay, _ = demo_transitions(config.out, "sac", env.action_space, gamma=0.8)
    env.close()
    assert np.isin(replay["actions"][:, 0], demos.executed_actions[:, 0]).all()
    assert not np.isin(replay["actions"][:, 0], demos.actions[:, 0]).all()
    with pytest.raises(DatasetError, match="other settings"):
        collect(CollectConfig(**{**config.__dict__, "action_noise": 0.1, "n_episodes": 3, "resume": True}))


def test_disturbed_discrete_collection_takes_random_meta_actions_and_keeps_the_rule_labels(tmp_path):
    config = _disturbed(tmp_path, "discrete", 1.0, "random")
    collect(config)
    demos = load_demonstrations(config.out)
    assert (demos.executed_actions != demos.actions).mean() > 0.6  # 4 of 5 random draws differ from the label
    with pytest.raises(ValueError, match="action noise is 1.5: use a probability"):
        _disturbed(tmp_path, "discrete", 1.5, "bad")
    with pytest.raises(ValueError, match="action noise is 0.9: use a std"):
        _disturbed(tmp_path, "continuous", 0.9, "bad")


def test_noise_on_the_speed_alone_disturbs_no_lane(tmp_path):
    """`noise_actions` restricts what a disturbance executes; the labels stay the rule's, and a resume with
    other noise actions is refused."""
    config = _disturbed(tmp_path, "discrete", 1.0, "speed")
    config = CollectConfig(**{**config.__dict__, "noise_actions": ("FASTER", "SLOWER")})
    collect(config)
    demos = load_demonstrations(config.out)
    assert set(np.unique(demos.executed_actions)) == {3, 4}  # every decision disturbed, onto FASTER or SLOWER
    assert (demos.actions == 1).any()  # the labels are the rule's: IDLE, never executed
    assert demos.metadata["noise_actions"] == ["FASTER", "SLOWER"]
    with pytest.raises(DatasetError, match="other settings"):
        collect(CollectConfig(**{**config.__dict__, "noise_actions": None, "n_episodes": 3, "resume": True}))


def _stats_alike(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64, bool])
def test_one_batch_quantile_stats_are_lerobots_bit_for_bit(dtype):
    from lerobot.datasets.compute_stats import RunningQuantileStats

    from drive.dataset import _fast_quantile_stats_class

    rng = np.random.default_rng(0)
    for n in (2, 3, 7, 30, 101):
        batch = np.concatenate(
            [
                rng.normal(3.0, 10.0, (n, 3)),
                np.full((n, 1), 0.25),  # constant: all bins share one edge
                np.zeros((n, 1)),  # constant at zero: its bins span +-1e-10
                rng.integers(-2, 3, (n, 2)),  # ties
                rng.normal(0.0, 1e-7, (n, 1)),  # a range of a few float32 steps
            ],
            axis=1,
        )
        batch = (batch > 0) if dtype is bool else batch.astype(dtype)
        lerobot, fast = RunningQuantileStats(), _fast_quantile_stats_class()()
        lerobot.update(batch)
        fast.update(batch)
        _stats_alike(lerobot.get_statistics(), fast.get_statistics())


def test_a_second_batch_falls_back_to_lerobots_histograms():
    from lerobot.datasets.compute_stats import RunningQuantileStats

    from drive.dataset import _fast_quantile_stats_class

    rng = np.random.default_rng(1)
    first, second = rng.normal(size=(20, 4)), rng.normal(2.0, 3.0, size=(15, 4))
    lerobot, fast = RunningQuantileStats(), _fast_quantile_stats_class()()
    for batch in (first, second):
        lerobot.update(batch)
        fast.update(batch)
    _stats_alike(lerobot.get_statistics(), fast.get_statistics())


def _parquet_rows(path: Path, folder: str) -> list[dict]:
    import pyarrow.parquet as pq

    return [
        row for file in sorted((path / folder).rglob("*.parquet")) for row in pq.read_table(file).to_pylist()
    ]


def test_the_commit_writer_writes_what_lerobots_writer_writes(tmp_path, monkeypatch):
    """drive writes image-free datasets a commit at a time; LeRobot's writer, frame by frame, must have
    written the same files: rows, schemas, episode records with their statistics, info, stats and tasks."""
    import json

    import pyarrow.parquet as pq

    from drive import dataset
    from drive.collect import _dataset_spec
    from drive.rollout import ExpertSource, run_episodes

    for action in ("discrete", "continuous"):
        config = CollectConfig(
            scenario=ScenarioConfig(duration_s=6, action=action),
            expert="rule" if action == "discrete" else "pursuit",
            n_episodes=5,
        )
        spec = _dataset_spec(config)
        episodes = list(run_episodes(config.scenario, ExpertSource(config.expert), range(5)))
        written = {}
        for array_writer in (False, True):
            monkeypatch.setattr(dataset, "_ARRAY_WRITER", array_writer)
            out = tmp_path / f"{action}-{array_writer}"
            dataset.write_episodes(out, spec, episodes[:3], "drive")
            dataset.write_episodes(out, spec, episodes[3:], "drive")  # an append: new files after the first
            written[array_writer] = out
        lerobot, drive_writer = written[False], written[True]
        for name in ("meta/info.json", "meta/stats.json"):
            assert json.loads((lerobot / name).read_text()) == json.loads(
                (drive_writer / name).read_text()
            ), name
        for folder in ("data", "meta/episodes"):
            files = sorted(f.relative_to(lerobot) for f in (lerobot / folder).rglob("*.parquet"))
            assert files == sorted(
                f.relative_to(drive_writer) for f in (drive_writer / folder).rglob("*.parquet")
            )
            assert all(
                pq.read_schema(lerobot / f).equals(pq.read_schema(drive_writer / f), check_metadata=True)
                for f in files
            )
            assert _parquet_rows(lerobot, folder) == _parquet_rows(drive_writer, folder), folder
        assert _parquet_rows(lerobot, "meta") == _parquet_rows(drive_writer, "meta")  # tasks
        a, b = load_demonstrations(lerobot), load_demonstrations(drive_writer)
        assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)
        item_a, item_b = open_lerobot(lerobot)[20], open_lerobot(drive_writer)[20]
        assert all(
            np.array_equal(np.asarray(item_a[k]), np.asarray(item_b[k])) for k in item_a if k != "task"
        )
