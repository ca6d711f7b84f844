"""`drive pipeline` on a tiny config: every stage runs, a rerun skips them all, a changed stage reruns alone."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import drive
import drive.pipeline as pipeline_module
from drive.bc import FitConfig
from drive.dagger import CLASS_BALANCE, DAggerConfig
from drive.dataset import read_metadata
from drive.evaluate import EvalConfig
from drive.finetune import FinetuneConfig
from drive.pipeline import PipelineConfig

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}

TINY = """
name = "tiny"
seed = 0
workers = 1  # in-process: spawning worker pools would cost more than these few episodes

[scenario]
name = "highway-fast"
duration_s = 6

[collect]
expert = "rule"
episodes = 4

[bc]
n_epochs = 2

[dagger]
n_rounds = 1
n_episodes_per_round = 2
n_eval_episodes = 2

[ppo]
init = "dagger"
total_timesteps = 128
critic_warmup_steps = 64
n_steps = 32
batch_size = 32
eval_every = 128
n_eval_episodes = 2
n_envs = 1

[continuous]
enabled = true
expert = "pursuit"
episodes = 3

[sac]
total_timesteps = 60
critic_warmup_steps = 30
batch_size = 32
eval_every = 60
n_eval_episodes = 2
n_envs = 1

[dqn]
enabled = true
total_timesteps = 64
pretrain_steps = 32
batch_size = 32
eval_every = 64
n_eval_episodes = 2
n_envs = 1

[td3]
enabled = true
total_timesteps = 60
critic_warmup_steps = 30
batch_size = 32
eval_every = 60
n_eval_episodes = 2
n_envs = 1

[scratch]
ppo = true
sac = true
dqn = true
td3 = true

[eval]
n_episodes = 3
autonomy_mode = "counting"
n_videos = 0
"""


def run(config: Path, run_dir: Path, rc: int = 0) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "drive",
            "pipeline",
            "--config",
            str(config),
            "--run-dir",
            str(run_dir),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=900,
    )
    assert result.returncode == rc, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    config = root / "tiny.toml"
    config.write_text(TINY)
    run(config, root / "run")
    return config, root / "run"


def test_the_pipeline_produces_one_report_of_every_policy(pipeline):
    _, run_dir = pipeline
    summary = json.loads((run_dir / "report" / "summary.json").read_text())
    assert list(summary["policies"]) == [
        "rule",
        "bc",
        "dagger",
        "ppo-finetuned",
        "ppo-scratch",
        "bc-dqn",
        "dqn-finetuned",
        "dqn-scratch",
        "pursuit",
        "bc-continuous",
        "sac-finetuned",
        "sac-scratch",
        "bc-td3",
        "td3-finetuned",
        "td3-scratch",
    ]
    assert (run_dir / "report" / "report.html").is_file() and (run_dir / "report" / "summary.md").is_file()
    recorded = json.loads((run_dir / "config.json").read_text())
    assert recorded["config"]["name"] == "tiny" and "versions" in recorded and "git_commit" in recorded


def test_the_headline_table_names_each_policy_with_what_it_cost(pipeline):
    _, run_dir = pipeline
    rows = [line for line in (run_dir / "headline.md").read_text().splitlines() if line.startswith("| ")][1:]
    steps = {row.split(" | ")[0].lstrip("| "): row.split(" | ")[1] for row in rows}
    assert list(steps) == [
        "rule",
        "bc",
        "dagger",
        "ppo-finetuned",
        "ppo-scratch",
        "bc-dqn",
        "dqn-finetuned",
        "dqn-scratch",
        "pursuit",
        "bc-continuous",
        "sac-finetuned",
        "sac-scratch",
        "bc-td3",
        "td3-finetuned",
        "td3-scratch",
    ]
    assert steps["rule"] == "- (expert)" and steps["bc"].endswith("expert-labelled")
    assert "RL" in steps["ppo-finetuned"] and "expert-labelled" in steps["ppo-finetuned"]
    assert "RL" in steps["sac-scratch"] and "expert-labelled" not in steps["sac-scratch"]
    assert "RL" in steps["dqn-finetuned"] and "expert-labelled" in steps["td3-finetuned"]


def test_the_verdict_judges_each_learned_policy_against_its_expert_and_its_start(pipeline):
    import pandas as pd

    from drive.metrics import paired_differences

    _, run_dir = pipeline
    lines = (run_dir / "verdict.txt").read_text().splitlines()
    assert lines[0].startswith("rule track") and any(line.startswith("pursuit track") for line in lines)
    judged = [line.split()[0] for line in lines if line.startswith("  ") and line.split()[0] != "vs"]
    assert judged == [
        "bc",
        "dagger",
        "ppo-finetuned",
        "ppo-scratch",
        "bc-dqn",
        "dqn-finetuned",
        "dqn-scratch",
        "bc-continuous",
        "sac-finetuned",
        "sac-scratch",
        "bc-td3",
        "td3-finetuned",
        "td3-scratch",
    ]
    assert (
        sum(" vs bc:" in line for line in lines) == 1
        and sum(" vs bc-continuous:" in line for line in lines) == 1
    )
    # The value-based family against its own start and against the other family from the same demonstrations.
    for other in ("bc-dqn", "ppo-finetuned", "bc-td3", "sac-finetuned"):
        assert sum(f" vs {other}:" in line for line in lines) == 1, other
    # The figures are the report's: DAgger against BC on the same seeds, McNemar's p-value included.
    table = pd.read_parquet(run_dir / "stages" / "eval-discrete" / "report" / "episodes.parquet")
    rows = {
        k: table[(table["policy"] == k) & (table["mode"] == "counting")].to_dict("records")
        for k in ("dagger", "bc")
    }
    p = paired_differences(rows["dagger"], rows["bc"], np.random.default_rng(0))["collision_diff_p"]
    rate = lambda k: 100 * np.mean([r["collision"] for r in rows[k]])
    expected = f"vs bc: collisions {rate('dagger'):.1f}% vs {rate('bc'):.1f}%"
    line = next(line for line in lines if " vs bc:" in line)
    assert expected in line and ("McNemar p<0.001" if p < 0.001 else f"McNemar p={p:.2g}") in line


def test_a_rerun_skips_every_stage(pipeline):
    config, run_dir = pipeline
    result = run(config, run_dir)
    stages = json.loads((run_dir / "pipeline.json").read_text())
    assert set(stages["skipped"]) == set(stages["stages"])
    assert "running" not in result.stderr
    assert result.stdout.endswith((run_dir / "verdict.txt").read_text())  # the run ends with its verdict


def test_the_experts_thresholds_key_the_stages_they_teach(pipeline):
    # A retuned expert changes these keys, so its demonstrations and labels are made again, not reused.
    _, run_dir = pipeline
    for stage, dataset in (
        ("collect", "collect"),
        ("dagger", "collect"),
        ("collect-continuous", "collect-continuous"),
    ):
        keyed = json.loads((run_dir / "stages" / stage / "stage.json").read_text())["settings"][
            "expert_settings"
        ]
        recorded = read_metadata(run_dir / "stages" / dataset / "dataset")["expert_settings"]
        assert keyed is not None and keyed == recorded, stage


def test_a_stage_is_keyed_by_its_whole_config_defaults_included(pipeline):
    # Settings the config file leaves to their defaults key the stage too, so changing a default reruns it.
    _, run_dir = pipeline
    settings = lambda stage: json.loads((run_dir / "stages" / stage / "stage.json").read_text())["settings"]
    ppo = settings("ppo-finetune")
    assert ppo["gamma"] == FinetuneConfig.gamma and ppo["best_by"] == FinetuneConfig.best_by
    assert ppo["kl_weight"] == FinetuneConfig.kl_weight and settings("ppo-scratch")["kl_weight"] == 0.0
    assert (
        settings("sac-scratch")["demo_ratio"] == 0.0 and settings("sac-scratch")["critic_warmup_steps"] == 0
    )
    assert settings("dqn-scratch")["pretrain_steps"] == 0 and settings("dqn-finetune")["pretrain_steps"] == 32
    assert settings("bc-td3")["algorithm"] == "td3" and settings("td3-finetune")["exploration"] == 0.05
    assert settings("bc")["fit"]["learning_rate"] == FitConfig.learning_rate
    assert settings("dagger")["beta"] is not None and "metrics" in settings("eval-discrete")
    # Where a stage reads and writes, and how many workers it has, do not change its result.
    assert not {"out", "init", "n_eval_workers", "progress"} & set(ppo)
    assert "sim" not in ppo["scenario"]


@pytest.mark.slow
def test_a_changed_setting_reruns_its_stage_and_those_downstream(pipeline, tmp_path):
    _, run_dir = pipeline
    changed = tmp_path / "changed.toml"
    changed.write_text(TINY.replace("[eval]\nn_episodes = 3", "[eval]\nn_episodes = 2"))
    run(changed, run_dir)
    stages = json.loads((run_dir / "pipeline.json").read_text())
    assert "eval-discrete" not in stages["skipped"] and "eval-continuous" not in stages["skipped"]
    assert {"collect", "bc", "dagger", "ppo-finetune", "sac-finetune"} <= set(stages["skipped"])


def test_dagger_fitting_keys_override_bcs_for_the_refits_only(tmp_path):
    path = tmp_path / "dagger.toml"
    path.write_text(
        TINY.replace("n_eval_episodes = 2\n", "n_eval_episodes = 2\nbatch_size = 256\npatience = 5\n", 1)
    )
    config = PipelineConfig.from_toml(path)
    aggregation = next(c for c in config.stage_configs() if isinstance(c, DAggerConfig))
    assert (aggregation.fit.batch_size, aggregation.fit.patience, aggregation.n_rounds) == (256, 5, 1)
    assert aggregation.fit.class_balance == CLASS_BALANCE  # what [dagger] leaves is still [bc]'s or DAgger's
    assert "batch_size" not in config.bc
    path.write_text(TINY.replace("n_eval_episodes = 2\n", 'n_eval_episodes = 2\npatience = "5"\n', 1))
    result = run(path, tmp_path / "run", rc=2)
    assert "patience" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_bcs_ensemble_key_sets_the_discrete_bcs_members_and_nothing_of_daggers_refits(tmp_path):
    from drive.bc import BCConfig

    path = tmp_path / "ensemble.toml"
    path.write_text(TINY.replace("[bc]\nn_epochs = 2\n", "[bc]\nn_epochs = 2\nensemble = 3\n"))
    config = PipelineConfig.from_toml(path)
    cloning = next(c for c in config.stage_configs() if isinstance(c, BCConfig))
    aggregation = next(c for c in config.stage_configs() if isinstance(c, DAggerConfig))
    assert cloning.ensemble == 3 and cloning.fit.n_epochs == aggregation.fit.n_epochs == 2
    path.write_text(TINY.replace("[bc]\nn_epochs = 2\n", "[bc]\nn_epochs = 2\nensemble = 0\n"))
    result = run(path, tmp_path / "run", rc=2)
    assert "ensemble is 0" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_collects_noise_actions_key_disturbs_the_discrete_demonstrations_alone(tmp_path, monkeypatch):
    import drive.collect
    from drive.collect import CollectConfig

    path = tmp_path / "noise.toml"
    speed = 'action_noise = 0.2\nnoise_actions = ["IDLE", "FASTER", "SLOWER"]\n'
    path.write_text(TINY.replace("episodes = 4\n", "episodes = 4\n" + speed, 1))
    config = PipelineConfig.from_toml(path)
    discrete, continuous = (c for c in config.stage_configs() if isinstance(c, CollectConfig))
    assert (discrete.action_noise, discrete.noise_actions) == (0.2, ("IDLE", "FASTER", "SLOWER"))
    assert (continuous.action_noise, continuous.noise_actions) == (0.0, None)

    class Collected(Exception):
        pass

    def stop(collection: CollectConfig) -> None:  # the run's own collect stage, stopped before it records
        raise Collected(collection)

    monkeypatch.setattr(drive.collect, "collect", stop)
    with pytest.raises(Collected) as stopped:
        pipeline_module.run_pipeline(config, tmp_path / "run", progress=False)
    assert stopped.value.args[0].noise_actions == ("IDLE", "FASTER", "SLOWER")
    path.write_text(TINY.replace("episodes = 4\n", 'episodes = 4\nnoise_actions = ["FASTER"]\n', 1))
    result = run(path, tmp_path / "bad", rc=2)
    assert "--action-noise" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    path.write_text(
        TINY.replace("episodes = 4\n", "episodes = 4\naction_noise = 0.2\nnoise_actions = [1]\n", 1)
    )
    result = run(path, tmp_path / "bad", rc=2)
    assert "[collect] noise_actions = [1] is not a list of items each a string" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    path.write_text(TINY.replace("episodes = 3\n", 'episodes = 3\nnoise_actions = ["FASTER"]\n', 1))
    result = run(path, tmp_path / "bad", rc=2)
    assert "unknown key noise_actions in [continuous]" in result.stderr
    assert not (tmp_path / "bad" / "stages").exists()


def test_a_bad_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("[scratch]", "[scratchh]"))
    result = run(bad, tmp_path / "run", rc=2)
    assert "unknown section or key scratchh" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    # A misspelt stage setting is caught before any stage runs, not after the stages before it.
    bad.write_text(TINY.replace("total_timesteps = 60", "total_timestep = 60"))
    result = run(bad, tmp_path / "run", rc=2)
    assert (
        "unknown key total_timestep in [sac]" in result.stderr
        and len(result.stderr.strip().splitlines()) == 1
    )
    bad.write_text(TINY.replace('init = "dagger"', 'init = "dagge"'))
    result = run(bad, tmp_path / "run", rc=2)
    assert "[ppo] init = 'dagge'" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "stages").exists()


def test_a_stage_recorded_before_a_setting_existed_is_not_rerun(pipeline):
    # A setting drive gained since a stage ran, left at its default, says the stage would run as it did.
    config, run_dir = pipeline
    path = run_dir / "stages" / "eval-continuous" / "stage.json"
    record = json.loads(path.read_text())
    assert record["settings"]["seed_range"] == EvalConfig.seed_range
    del record["settings"]["seed_range"]
    record["key"] = pipeline_module._key(record["settings"], record["input_keys"])
    path.write_text(json.dumps(record))
    run(config, run_dir)
    stages = json.loads((run_dir / "pipeline.json").read_text())
    assert set(stages["skipped"]) == set(stages["stages"])
    assert stages["stages"]["eval-continuous"] == record["key"]


def test_a_missing_setting_away_from_its_default_reruns_the_stage():
    settings = {"n_episodes": 3, "seed_range": "eval", "scenario": {"density": 1.0, "lanes": 4}}
    defaults = {"n_episodes": 2500, "seed_range": "eval", "scenario": {"density": 1.0, "lanes": 4}}
    record = {"drive": drive.__version__, "input_keys": ["a1"], "settings": {"n_episodes": 3, "scenario": {}}}
    assert pipeline_module.recorded_as_now(record, settings, defaults, ["a1"])
    assert not pipeline_module.recorded_as_now(
        record, {**settings, "seed_range": "validation"}, defaults, ["a1"]
    )
    assert not pipeline_module.recorded_as_now(record, settings, defaults, ["b2"])  # its inputs changed
    assert not pipeline_module.recorded_as_now({**record, "drive": "0.0.0"}, settings, defaults, ["a1"])
    lacking = {"drive": drive.__version__, "input_keys": ["a1"], "settings": {"seed_range": "eval"}}
    assert not pipeline_module.recorded_as_now(lacking, settings, defaults, ["a1"])  # 3 episodes, not 2,500
