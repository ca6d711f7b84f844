"""A golden run of the whole chain: collect, BC, a DAgger round, a PPO fine-tune, eval.

tests/golden.json holds the digests of a fixed small run: dataset columns, policy weights and the figures of
summary.json, DAgger's rounds and fine-tuning's curve. Refactoring must leave every one of them as it is;
a deliberate change of results re-records the file (`python tests/test_golden.py --record`) and says why in
CHANGED_BY_DESIGN.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

GOLDEN_FILE = Path(__file__).with_name("golden.json")
# Figures that depend on the clock, the machine or the paths, not on the simulation or the learning.
NOT_RESULTS = ("seconds", "elapsed_s", "rollout_s", "round_s", "samples_per_s")
# Every re-recording of golden.json: the figures a deliberate change altered, and why. The test compares all
# figures with the file as it now stands.
CHANGED_BY_DESIGN: dict[str, str] = {
    "dagger/rounds/*/mean_speed_mps*, score_ci*, finetune/curve/*/mean_speed_mps_ci*, score_ci*": (
        "added: DAgger's and fine-tuning's validation rows are one function's now, with every figure's interval"
    ),
    "dagger/rounds/*/return_ci_* -> return_mean_ci_*, eval/summary/*/return_ci -> return_mean_ci": (
        "renamed, values equal: summary.json's return interval is named like every other mean's"
    ),
    "weights/bc, weights/dagger, weights/ppo, dagger/rounds/0/val_loss (1.9014835 -> 1.9014834)": (
        "BC now sets torch's training thread count before it builds the network: its initial weights depended "
        "on the process's thread count (2 in a fresh process here, 1 after another stage had trained); every "
        "dataset, DAgger figure and evaluation is unchanged"
    ),
    "ego.on_road of every dataset": "unchanged: the corner test agrees with highway-env's flag on these episodes",
    "eval/summary/*/paired_*_diff_p, paired_*_only_this, paired_*_only_base, paired_seeds": (
        "added: p-values of the paired differences (McNemar's exact test for collisions, the paired bootstrap "
        "otherwise) and the counts behind them; every figure of the chain is unchanged, with every stage now "
        "on the batched core by default"
    ),
}


def _digest(array: Any) -> str:
    array = np.ascontiguousarray(np.asarray(array))
    return hashlib.sha256(
        str(array.dtype).encode() + str(array.shape).encode() + array.tobytes()
    ).hexdigest()[:16]


def _dataset_digests(path: Path) -> dict[str, str]:
    from drive.dataset import load_demonstrations

    demos = load_demonstrations(path)
    columns = {
        name: getattr(demos, name)
        for name in (
            "observations",
            "actions",
            "executed_actions",
            "rewards",
            "dones",
            "crashed",
            "seeds",
            "episode_index",
            "rounds",
            "learner_acted",
        )
    }
    columns.update({f"ego.{name}": values for name, values in demos.ego.items()})
    return {name: _digest(values) for name, values in sorted(columns.items())}


def _weights_digest(path: Path) -> str:
    from drive.policies import load_model

    model = load_model(path)
    network = model.policy
    state = network.state_dict()
    h = hashlib.sha256()
    for name in sorted(state):
        h.update(name.encode())
        h.update(state[name].detach().numpy().tobytes())
    return h.hexdigest()[:16]


def _figures(value: Any) -> Any:
    """Numbers of a summary, row or curve, recursively, without those that depend on the clock."""
    if isinstance(value, dict):
        return {
            k: _figures(v)
            for k, v in sorted(value.items())
            if k not in NOT_RESULTS and not isinstance(v, str)
        }
    if isinstance(value, list):
        return [_figures(v) for v in value if not isinstance(v, str)]
    return value


def run_chain(root: Path) -> dict[str, Any]:
    """Run the fixed small chain under `root` and return its digests."""
    from drive.bc import BCConfig, FitConfig, train_bc
    from drive.collect import CollectConfig, collect
    from drive.dagger import DAggerConfig, run_dagger
    from drive.envs import ScenarioConfig
    from drive.evaluate import EvalConfig, evaluate
    from drive.finetune import FinetuneConfig, finetune

    scenario = ScenarioConfig(name="highway-fast", duration_s=8)
    continuous = scenario.replace(action="continuous")
    quick = FitConfig(n_epochs=3, batch_size=32)
    collect(CollectConfig(scenario=scenario, expert="rule", n_episodes=4, out=root / "rule", progress=False))
    collect(
        CollectConfig(
            scenario=continuous,
            expert="pursuit",
            n_episodes=3,
            action_noise=0.05,
            out=root / "pursuit",
            progress=False,
        )
    )
    # The recorded figures are of a single fit, from before an ensemble was BC's default.
    train_bc(BCConfig(dataset=root / "rule", out=root / "bc", ensemble=1, fit=quick, progress=False))
    train_bc(
        BCConfig(dataset=root / "pursuit", out=root / "sac-bc", algorithm="sac", fit=quick, progress=False)
    )
    dagger = run_dagger(
        DAggerConfig(
            scenario=scenario,
            init=root / "bc",
            out=root / "dagger",
            n_rounds=1,
            n_episodes_per_round=2,
            n_eval_episodes=2,
            fit=quick,
            progress=False,
        )
    )
    tuned = finetune(
        FinetuneConfig(
            algorithm="ppo",
            scenario=scenario,
            init=root / "bc",
            out=root / "ppo",
            total_timesteps=96,
            n_envs=1,
            n_steps=32,
            batch_size=16,
            critic_warmup_steps=32,
            eval_every=64,
            n_eval_episodes=2,
            n_eval_workers=1,
            progress=False,
        )
    )
    report = evaluate(
        EvalConfig(
            scenario=scenario,
            policies=("rule", f"bc={root / 'bc'}", f"dagger={root / 'dagger'}", f"ppo={root / 'ppo'}"),
            n_episodes=3,
            out=root / "report",
            autonomy_mode="both",
            n_videos=0,
            progress=False,
        )
    )
    policies = report.summary["policies"]
    return {
        "dataset/rule": _dataset_digests(root / "rule"),
        "dataset/pursuit": _dataset_digests(root / "pursuit"),
        "dataset/dagger": _dataset_digests(root / "dagger" / "dataset"),
        "weights/bc": _weights_digest(root / "bc"),
        "weights/sac-bc": _weights_digest(root / "sac-bc"),
        "weights/dagger": _weights_digest(root / "dagger"),
        "weights/ppo": _weights_digest(root / "ppo"),
        "dagger/rounds": _figures(dagger.rounds),
        "finetune/curve": _figures(tuned.curve),
        "eval/summary": _figures(policies),
    }


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        return {k: v for key, value in data.items() for k, v in _flatten(value, f"{prefix}{key}/").items()}
    if isinstance(data, list):
        return {k: v for i, value in enumerate(data) for k, v in _flatten(value, f"{prefix}{i}/").items()}
    return {prefix.rstrip("/"): data}


def test_the_chain_gives_the_recorded_results(tmp_path):
    recorded = _flatten(json.loads(GOLDEN_FILE.read_text()))
    now = _flatten(run_chain(tmp_path))
    missing = sorted(set(recorded) - set(now))
    added = sorted(set(now) - set(recorded))
    changed = sorted(
        k
        for k in set(recorded) & set(now)
        if recorded[k] != now[k]
        and not (
            isinstance(recorded[k], float)
            and isinstance(now[k], float)
            and np.isnan(recorded[k])
            and np.isnan(now[k])
        )
    )
    assert not missing and not added, f"figures missing: {missing[:10]}; figures added: {added[:10]}"
    assert not changed, "changed: " + "; ".join(f"{k}: {recorded[k]} -> {now[k]}" for k in changed[:10])


if __name__ == "__main__" and "--record" in sys.argv:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        GOLDEN_FILE.write_text(json.dumps(run_chain(Path(folder)), indent=1, sort_keys=True) + "\n")
    print(f"recorded {GOLDEN_FILE}")
elif __name__ == "__main__":
    pytest.main([__file__])
