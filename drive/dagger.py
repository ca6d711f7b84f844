"""DAgger (Ross, Gordon & Bagnell 2011, arXiv 1011.0686): the learner drives, the expert labels what it sees.

Each round rolls out the beta-mixture (the expert acts with probability beta, the learner otherwise),
records the expert's label at every visited state, appends the round to the LeRobot dataset, retrains
the policy on everything gathered so far, and evaluates it closed loop with `drive eval`'s metrics. An
interrupted run resumes after its last completed round. imitation's `algorithms/dagger.py` served as the
reference for the schedules.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from drive.bc import (
    FitConfig,
    check_demonstrations,
    decision_index,
    fit_affordances,
    fit_policy,
    recorded_defaults,
)
from drive.dataset import (
    DatasetError,
    DatasetSpec,
    Demonstrations,
    load_demonstrations,
    read_metadata,
    recover,
    write_episodes,
)
from drive.envs import ScenarioConfig, make_env
from drive.evaluate import validation_row
from drive.experts import check_expert_fits, expert_settings
from drive.experts.rule import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER
from drive.policies import (
    Device,
    PolicySource,
    check_device,
    check_fits,
    check_trained_settings,
    copy_policy,
    load_model,
    make_sb3_logger,
    model_card,
    model_path,
    read_card,
    resolve_device,
    save_policy,
)
from drive.rollout import LOCKSTEP_ENVS, Backend, ExpertSource, LabellingPolicy, labelled, run_episodes
from drive.runs import Progress, Run, copy_tree, identity, open_run, write_csv
from drive.seeding import scenario_seeds

logger = logging.getLogger(__name__)

BetaSchedule = Literal["linear", "exponential", "constant"]
STATE_FILE = "dagger-state.json"
ROUNDS_FILE = "rounds.csv"
# The learner's costly errors are rare decisions: braking where the expert changes lanes to escape a slower
# car. Weighting labels by frequency**-0.5 cut held-out collisions from 5.6% to 4.2% over 5 rounds of 200
# episodes, level with the expert on 500 further seeds (docs/RESULTS.md).
CLASS_BALANCE = 0.5
# Of the meta-actions that escape a crash, the calmest: IDLE, SLOWER, LANE_LEFT, LANE_RIGHT, FASTER.
ESCAPE_ORDER = (IDLE, SLOWER, LANE_LEFT, LANE_RIGHT, FASTER)


def beta_for_round(schedule: BetaSchedule, round_number: int, n_rounds: int, value: float) -> float:
    """Probability that the expert acts in round `round_number` (1-based; round 0 is the demonstrations).

    linear: 1 - r / n_rounds, reaching 0 in the last round (imitation's LinearBetaSchedule);
    exponential: value ** r; constant: value.
    """
    if schedule == "linear":
        return max(0.0, 1.0 - round_number / n_rounds)
    if schedule == "exponential":
        return value**round_number
    return value


@dataclass(frozen=True)
class DAggerConfig:
    """Who labels, which policy starts, how many rounds, and where the result goes."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    expert: str = "rule"
    """Expert that labels every visited state: rule, rule-far-lane, pursuit, planner or vi."""
    init: Path = Path("policies/highway-fast-bc")
    """Policy to start from (a drive BC policy folder); its dataset seeds the aggregate."""
    dataset: Path | None = None
    """Demonstrations to start the aggregate from (default: the dataset named in the init policy's card)."""
    out: Path = Path("policies/highway-fast-dagger")
    """Output folder: the final policy, dataset/ (LeRobot), rounds/, rounds.csv, logs/."""
    n_rounds: int = 5
    """DAgger rounds after the initial demonstrations."""
    n_episodes_per_round: int = 50
    """Mixture episodes rolled out (and labelled) per round."""
    beta: BetaSchedule = "linear"
    """Schedule of the expert's share: linear (1 - r/R), exponential (value^r) or constant (value)."""
    beta_value: float = 0.5
    """Decay factor of the exponential schedule, or the constant beta."""
    n_eval_episodes: int = 100
    """Validation episodes of each round's closed-loop evaluation (seeds no report uses)."""
    critical_weight: float = 1.0
    """Loss weight of the critical frames against the others' 1 (discrete actions): the states where the
    learner's action, with the expert driving on, crashes within `critical_horizon` decisions and the expert's
    own label does not (found by replaying each round's episodes, as AggreVaTe rolls out the expert). Most of a
    learner's disagreements cost nothing; these few are the crashes that are its own."""
    critical_horizon: int = 5
    """Decisions after a disagreement within which its crash counts for `critical_weight`."""
    escape_labels: bool = False
    """Relabel the states the expert itself does not drive out of (discrete actions): in every crashed episode of
    the aggregate, the demonstrations' included, where the expert's label crashes within `critical_horizon`
    decisions and another meta-action, the expert driving on after it, does not crash at all, that action
    becomes the label, and the frame weighs `critical_weight`. A teacher one replay better than the expert."""
    fit: FitConfig = field(default_factory=lambda: FitConfig(class_balance=CLASS_BALANCE))
    n_workers: int = 1
    """Worker processes for rollouts and evaluation."""
    n_envs: int = LOCKSTEP_ENVS
    """Envs each worker steps in lockstep on the batched core; results do not depend on the count."""
    backend: Backend = "local"
    """Where episodes run: local (worker processes here) or ray (Ray tasks, local or on a cluster)."""
    ray_address: str | None = None
    """Ray cluster to join with --backend ray (e.g. auto or ray://HEAD:10001); unset starts a local Ray."""
    overwrite: bool = False
    """Start again, deleting an earlier run at `out`; without it an unfinished run resumes."""
    device: Device = "auto"
    """Where training runs: auto (a CUDA GPU where one is visible, else the CPU), cpu or cuda. Rollouts and
    evaluations drive on the CPU."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        check_expert_fits(self.expert, self.scenario)
        if self.expert in ("idle", "random"):
            raise ValueError(
                f"{self.expert} is a reference policy, not an expert: label with rule, rule-far-lane, pursuit, planner or vi"
            )
        for name in ("n_rounds", "n_episodes_per_round", "n_eval_episodes", "n_workers", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"{name.removeprefix('n_').replace('_', ' ')} is {getattr(self, name)}: use at least 1"
                )
        if not (math.isfinite(self.critical_weight) and self.critical_weight >= 1.0):
            raise ValueError(f"critical weight is {self.critical_weight}: use 1 (off) or more")
        if self.critical_weight != 1.0 and self.scenario.action != "discrete":
            raise ValueError("--critical-weight compares meta-actions: use it with discrete actions")
        if self.escape_labels and self.scenario.action != "discrete":
            raise ValueError("--escape-labels tries every meta-action: use it with discrete actions")
        if self.critical_horizon < 1:
            raise ValueError(f"critical horizon is {self.critical_horizon}: use 1 or more decisions")
        if not 0.0 <= self.beta_value <= 1.0:
            raise ValueError(f"beta value is {self.beta_value}: use a probability in [0, 1]")
        if self.fit.affordance_weight and self.scenario.observation != "image":
            raise ValueError(
                "--affordance-weight teaches image features to read the lanes, and kinematics state them already: "
                "drop it, or pass --observation image"
            )
        check_device(self.device)

    def identity(self) -> dict[str, Any]:
        # The labeller's thresholds too: a resume must not mix labels from two versions of an expert.
        return {
            **identity(
                self, ("n_workers", "n_envs", "overwrite", "progress", "backend", "ray_address", "device")
            ),
            "expert_settings": expert_settings(self.expert, self.scenario),
        }


@dataclass(frozen=True)
class DAggerResult:
    out: Path
    rounds: list[dict[str, Any]]


class MixturePolicy(LabellingPolicy):
    """Acts as the expert with probability beta, else as the learner; always asks the expert for its label."""

    def __init__(
        self, learner: Any, expert: Any, beta: float, round_number: int, rng: np.random.Generator
    ) -> None:
        super().__init__(expert, round_number)
        self.learner, self.beta, self.rng = learner, beta, rng

    def choose(self, obs: Any, label: Any) -> tuple[Any, bool]:
        learner_action, _ = self.learner.predict(obs, deterministic=True)
        learner_acts = bool(self.rng.random() >= self.beta)
        return (learner_action if learner_acts else label), learner_acts


@dataclass(frozen=True)
class MixtureSource:
    """Picklable recipe for one episode's mixture, with a coin tied to the seed and round."""

    learner: str
    expert: str
    beta: float
    round_number: int

    def build(self, scenario: ScenarioConfig, env: Any, seed: int) -> MixturePolicy:
        learner = PolicySource(self.learner).build(scenario, env, seed)
        expert = ExpertSource(self.expert).build(scenario, env, seed)
        return MixturePolicy(
            learner,
            expert,
            self.beta,
            self.round_number,
            np.random.default_rng([seed, self.round_number, 0xDA66E]),
        )


class ReplayPolicy(LabellingPolicy):
    """Executes recorded actions, then the expert's labels from where they end."""

    def __init__(self, expert: Any, actions: tuple[int, ...]) -> None:
        super().__init__(expert, round_number=0)
        self.actions = actions

    def choose(self, obs: Any, label: Any) -> tuple[Any, bool]:
        decision = len(self.labels) - 1
        if decision < len(self.actions):
            return np.asarray(self.actions[decision]).reshape(np.shape(label)), True
        return label, False


@dataclass(frozen=True)
class ReplaySource:
    """Picklable recipe for replays: each seed's episode repeats its recorded prefix, then the expert drives."""

    expert: str
    prefixes: dict[int, tuple[int, ...]]

    def build(self, scenario: ScenarioConfig, env: Any, seed: int) -> ReplayPolicy:
        return ReplayPolicy(ExpertSource(self.expert).build(scenario, env, seed), self.prefixes[seed])


def replay_prefixes(
    scenario: ScenarioConfig, expert: str, tasks: list[tuple[int, tuple[int, ...]]], **engine: Any
) -> list[int | None]:
    """For each (seed, actions) of `tasks`: the decision at which the episode of `seed` crashes when it executes
    `actions` and the expert drives on (None: it does not crash).

    The replays run as slots that hold every seed at most once; `engine` goes to `run_episodes`."""
    crash_at: list[int | None] = [None] * len(tasks)
    pending = list(range(len(tasks)))
    while pending:
        slot: dict[int, int] = {}
        for i in pending:
            slot.setdefault(tasks[i][0], i)
        prefixes = {seed: tasks[i][1] for seed, i in slot.items()}
        for episode in run_episodes(
            scenario, ReplaySource(expert, prefixes), sorted(prefixes), record_frames=False, **engine
        ):
            crash_at[slot[episode.seed]] = len(episode) - 1 if episode.crashed else None
        taken = set(slot.values())
        pending = [i for i in pending if i not in taken]
    return crash_at


def replay_crashes(
    scenario: ScenarioConfig,
    expert: str,
    recorded: dict[int, tuple[int, ...]],
    lengths: dict[int, list[int]],
    **engine: Any,
) -> dict[tuple[int, int], int | None]:
    """(seed, n) -> the decision at which the episode of `seed` crashes when it executes its first n recorded
    actions and the expert drives on (None: it does not crash), for every n in `lengths[seed]`."""
    keys = [(seed, n) for seed, ns in lengths.items() for n in ns]
    tasks = [(seed, recorded[seed][:n]) for seed, n in keys]
    return dict(zip(keys, replay_prefixes(scenario, expert, tasks, **engine)))


def critical_frames(demos: Demonstrations, round_number: int, config: DAggerConfig) -> list[tuple[int, int]]:
    """(seed, decision) of each critical frame of a round: the learner acted against the label, and with the
    expert driving from the next decision the episode crashes within `critical_horizon` decisions, while with
    the expert taking the decision itself it does not.

    Each disagreement at decision t costs two replays of the recorded episode (its first t and t + 1 executed
    actions, the expert after), and an episode's replays share their prefixes; the simulation depends on the
    seed and the actions alone, so the replays rebuild the learner's states exactly."""
    in_round = np.flatnonzero(demos.rounds == round_number)
    decisions = decision_index(demos.episode_index)
    executed = demos.executed_actions.reshape(-1)
    disagreements: dict[int, list[int]] = {}
    for i in in_round:
        if demos.learner_acted[i] and executed[i] != demos.actions[i]:
            disagreements.setdefault(int(demos.seeds[i]), []).append(int(decisions[i]))
    if not disagreements:
        return []
    recorded = {
        int(seed): tuple(int(a) for a in executed[in_round][demos.seeds[in_round] == seed])
        for seed in disagreements
    }
    lengths = {seed: sorted({n for t in ts for n in (t, t + 1)}) for seed, ts in disagreements.items()}
    crash_at = replay_crashes(
        config.scenario,
        config.expert,
        recorded,
        lengths,
        n_workers=config.n_workers,
        num_envs=config.n_envs,
        backend=config.backend,
        ray_address=config.ray_address,
    )

    def crashes_by(seed: int, prefix: int, last: int) -> bool:
        decision = crash_at[(seed, prefix)]
        return decision is not None and decision <= last

    return [
        (seed, t)
        for seed, ts in sorted(disagreements.items())
        for t in ts
        if crashes_by(seed, t + 1, t + config.critical_horizon)
        and not crashes_by(seed, t, t + config.critical_horizon)
    ]


def _critical_mask(demos: Demonstrations, critical: dict[str, list[list[int]]]) -> np.ndarray:
    """(N,) True at the frames that `critical_frames` found, over every round so far."""
    marked = {(seed, t) for frames in critical.values() for seed, t in frames}
    decisions = decision_index(demos.episode_index)
    in_rounds = demos.rounds > 0  # the demonstrations of round 0 were the expert's own
    return np.array(
        [bool(r) and (int(s), int(t)) in marked for r, s, t in zip(in_rounds, demos.seeds, decisions)]
    )


def find_escapes(
    scenario: ScenarioConfig,
    expert: str,
    crashed: list[tuple[int, tuple[int, ...], tuple[int, ...]]],
    horizon: int,
    **engine: Any,
) -> list[tuple[int, int, int]]:
    """(seed, decision, action) of each escape in crashed episodes, given as (seed, executed actions, the expert's
    labels), each ending at its crash: a state within the last `horizon` decisions where the expert's label, with
    the expert driving on, crashes within `horizon` decisions, while another meta-action, with the expert driving
    on after it, does not crash in the rest of the episode; the action is the first of ESCAPE_ORDER that escapes.

    Such a label is one step of policy improvement on the expert (Bertsekas's rollout algorithm), at the states
    where the expert itself fails. Each state costs a replay per meta-action; `engine` goes to `run_episodes`."""
    tasks: list[tuple[int, tuple[int, ...]]] = []
    states: list[tuple[int, int, list[int]]] = []  # (seed, decision, the actions tried: the label first)
    for seed, actions, labels in crashed:
        crash = len(actions) - 1
        for t in range(max(0, crash - horizon + 1), crash + 1):
            tried = [labels[t], *(a for a in ESCAPE_ORDER if a != labels[t])]
            states.append((seed, t, tried))
            tasks += [(seed, actions[:t] + (a,)) for a in tried]
    crash_at = iter(replay_prefixes(scenario, expert, tasks, **engine) if tasks else [])
    escapes = []
    for seed, t, tried in states:
        outcomes = [next(crash_at) for _ in tried]
        if outcomes[0] is None or outcomes[0] > t + horizon:
            continue  # the expert's own label does not crash here
        escape = next((a for a, crash in zip(tried[1:], outcomes[1:]) if crash is None), None)
        if escape is not None:
            escapes.append((seed, t, escape))
    return escapes


def escape_labels(
    demos: Demonstrations, round_number: int, config: DAggerConfig
) -> list[tuple[int, int, int]]:
    """`find_escapes` in the crashed episodes of a round (round 0: the demonstrations), within
    `critical_horizon` decisions of each crash: the states the expert itself does not drive out of, from the
    rule's own crashes to those the learner drove into."""
    in_round = demos.rounds == round_number
    executed = demos.executed_actions.reshape(-1)
    crashed = []
    for seed in np.unique(demos.seeds[in_round & demos.crashed]):
        frames = np.flatnonzero(in_round & (demos.seeds == seed))  # in decision order, the crash last
        frames = frames[: int(np.flatnonzero(demos.crashed[frames])[0]) + 1]
        crashed.append(
            (int(seed), tuple(int(a) for a in executed[frames]), tuple(int(a) for a in demos.actions[frames]))
        )
    return find_escapes(
        config.scenario,
        config.expert,
        crashed,
        config.critical_horizon,
        n_workers=config.n_workers,
        num_envs=config.n_envs,
        backend=config.backend,
        ray_address=config.ray_address,
    )


def _escape_overrides(
    demos: Demonstrations, escapes: dict[str, list[list[int]]]
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) labels with the escapes that `escape_labels` found in place, and (N,) True at the frames they
    replace, over every round so far."""
    found = {(int(r), s, t): a for r, frames in escapes.items() for s, t, a in frames}
    decisions = decision_index(demos.episode_index)
    labels, marked = demos.actions.copy(), np.zeros(len(demos.actions), dtype=bool)
    for i, key in enumerate(zip(demos.rounds.tolist(), demos.seeds.tolist(), decisions.tolist())):
        if key in found:
            labels[i], marked[i] = found[key], True
    return labels, marked


def _round_figures(demos: Demonstrations, round_number: int, discrete: bool) -> tuple[float, float]:
    """The round's learner share, and its agreement on the states where the learner drove: the share of
    its actions equal to the label (discrete) or the mean absolute difference to it (continuous).

    Read from the dataset's frames of the round, so a round resumed after its episodes were written
    reports the same figures as one run straight through."""
    in_round = demos.rounds == round_number
    if not in_round.any():
        return float("nan"), float("nan")
    acted = in_round & demos.learner_acted
    learner_share = float(acted.sum() / in_round.sum())
    if not acted.any():
        return learner_share, float("nan")
    executed, labels = demos.executed_actions[acted], demos.actions[acted]
    agreement = float((executed == labels).mean()) if discrete else float(np.abs(executed - labels).mean())
    return learner_share, agreement


def _dataset_spec(path: Path) -> DatasetSpec:
    meta = read_metadata(path)
    return DatasetSpec(
        fps=int(meta["fps"]),
        observation_shape=tuple(meta["observation_shape"]),
        image_shape=tuple(meta["image_shape"]) if meta.get("image_shape") else None,
        action_kind=meta["action_kind"],
        action_dim=int(meta["action_dim"]),
        n_actions=meta.get("n_actions"),
        metadata={k: v for k, v in meta.items() if k not in ("seeds",)},
    )


def _initial_demonstrations(config: DAggerConfig) -> Path:
    """The dataset round 0 copies: --dataset, else the one the init policy's card names; checked against the
    scenario."""
    source = Path(config.dataset) if config.dataset else None
    if source is None:
        recorded = read_card(Path(config.init)).get("dataset", {}).get("path")
        source = Path(recorded) if recorded else None
    if source is None or not (source / "meta").is_dir():
        if config.dataset:
            raise DatasetError(f"--dataset {source} holds no dataset: give one that drive collect wrote")
        raise DatasetError(
            f"no initial demonstrations: the init policy's card names {source or 'none'}; pass --dataset"
        )
    scenario = ScenarioConfig.from_dict(read_metadata(source)["scenario"])
    if scenario != config.scenario:
        recorded, asked = scenario.to_dict(), config.scenario.to_dict()
        differing = ", ".join(
            f"{k} {recorded[k]} there, {asked[k]} here" for k in asked if recorded[k] != asked[k]
        )
        raise DatasetError(
            f"{source} was recorded on other scenario settings ({differing}): DAgger adds to one scenario's "
            "dataset, so pass its settings or collect demonstrations with these (drive collect)"
        )
    return source


def _start(config: DAggerConfig) -> tuple[Run, Path]:
    """Create or resume the run folder; returns the run and the aggregate dataset's path."""
    model_path(config.init)  # a one-line error now if --init holds no policy
    env = make_env(config.scenario)
    try:  # before the run folder exists: a refused start leaves nothing behind
        check_fits(
            load_model(Path(config.init)),
            env,
            str(config.init),
            "start from a policy trained on this scenario",
        )
        check_trained_settings(Path(config.init), config.scenario)
    finally:
        env.close()
    inputs = (Path(config.init), *([Path(config.dataset)] if config.dataset else []))
    run = open_run(
        config.out,
        "dagger",
        config.identity(),
        defaults=recorded_defaults(DAggerConfig().identity()),
        overwrite=config.overwrite,
        inputs=inputs,
        what="a DAgger run",
    )
    dataset = run.work / "dataset"
    if "completed_round" in run.state:
        logger.info("resuming %s after round %d", run.out, run.state["completed_round"])
        recover(dataset)  # a commit of the round that the killed run was writing
        return run, dataset
    try:
        source = _initial_demonstrations(config)
    except DatasetError:
        run.abandon()  # nothing of the run was written yet: a refused start leaves no state behind
        raise
    # Round 0: the demonstrations, copied so the source stays untouched (replacing a copy that a run killed
    # before it recorded round 0 left).
    copy_tree(source, dataset)
    run.state.update(completed_round=0, policy=str(config.init), rounds=[])
    run.save()
    return run, dataset


def run_dagger(config: DAggerConfig) -> DAggerResult:
    """Run the remaining DAgger rounds; the final policy lands in `config.out` with its model card."""
    run, dataset = _start(config)
    state, out = run.state, run.work
    discrete = config.scenario.action == "discrete"
    init_card = read_card(Path(config.init))
    algorithm = init_card.get("algorithm", "ppo")
    sb3_logger = make_sb3_logger(out / "logs")
    spec = _dataset_spec(dataset)
    bar = Progress(
        total=config.n_rounds,
        initial=state["completed_round"],
        desc="dagger rounds",
        unit="round",
        disable=not config.progress,
    )
    for round_number in range(state["completed_round"] + 1, config.n_rounds + 1):
        start = time.perf_counter()
        beta = beta_for_round(config.beta, round_number, config.n_rounds, config.beta_value)
        seeds = scenario_seeds(
            "dagger", (round_number - 1) * config.n_episodes_per_round, config.n_episodes_per_round
        )
        recorded = set(read_metadata(dataset)["seeds"])
        source = MixtureSource(state["policy"], config.expert, beta, round_number)
        episodes = list(
            run_episodes(
                config.scenario,
                source,
                [s for s in seeds if s not in recorded],
                n_workers=config.n_workers,
                num_envs=config.n_envs,
                record_frames=False,
                backend=config.backend,
                ray_address=config.ray_address,
            )
        )
        write_episodes(
            dataset,
            spec,
            [labelled(e, discrete) for e in episodes],
            task=f"drive {config.scenario.name}: DAgger round {round_number}, {config.expert} labels",
        )
        rollout_s = time.perf_counter() - start
        demos = load_demonstrations(dataset)
        learner_share, agreement = _round_figures(demos, round_number, discrete)
        model = load_model(Path(state["policy"]), resolve_device(config.device))
        check_demonstrations(demos, config.scenario, model, algorithm, str(dataset))
        labels, weighted = demos.actions, np.zeros(len(demos.actions), dtype=bool)
        critical, escapes = state.get("critical_frames", {}), state.get("escape_labels", {})
        if config.critical_weight != 1.0:
            if str(round_number) not in critical:
                critical[str(round_number)] = [list(f) for f in critical_frames(demos, round_number, config)]
                state["critical_frames"] = critical
                run.save()  # a resumed round does not replay again
            weighted |= _critical_mask(demos, critical)
        if config.escape_labels:
            for r in range(round_number + 1):  # round 0, the expert's own demonstrations, with round 1
                if str(r) not in escapes:
                    escapes[str(r)] = [list(f) for f in escape_labels(demos, r, config)]
                    logger.info("round %d: %d escape labels", r, len(escapes[str(r)]))
            state["escape_labels"] = escapes
            run.save()
            labels, relabelled = _escape_overrides(demos, escapes)
            weighted |= relabelled
        replayed = config.critical_weight != 1.0 or config.escape_labels
        frame_weights = np.where(weighted, config.critical_weight, 1.0) if replayed else None
        fit = fit_policy(
            model,
            algorithm,
            demos.observations,
            labels,
            demos.episode_index,
            config.fit,
            sb3_logger=sb3_logger,
            log_prefix=f"dagger/round_{round_number}",
            progress=False,
            affordances=fit_affordances(demos, config.scenario, config.fit),
            frame_weights=frame_weights,
        )
        round_dir = out / "rounds" / f"round-{round_number}"
        card = model_card(
            "dagger",
            model,
            config.scenario,
            algorithm,
            init_card.get("network"),
            round=round_number,
            beta=beta,
            expert=config.expert,
            expert_settings=state["config"]["expert_settings"],
            init=str(config.init),
            training={**asdict(config.fit), **fit.record()},
            dataset={"path": str(dataset), "episodes": demos.n_episodes, "frames": len(demos.actions)},
        )
        save_policy(model, round_dir, card)
        evaluation = validation_row(
            config.scenario,
            round_dir,
            n_episodes=config.n_eval_episodes,
            n_workers=config.n_workers,
            n_envs=config.n_envs,
            backend=config.backend,
            ray_address=config.ray_address,
            reference_cache=out / "reference-distances.json",
        )
        row = {
            "round": round_number,
            "beta": beta,
            "episodes_added": len(np.unique(demos.seeds[demos.rounds == round_number])),
            "dataset_episodes": demos.n_episodes,
            "dataset_frames": len(demos.actions),
            "learner_share": learner_share,
            "expert_agreement" if discrete else "expert_action_mae": agreement,
            **(
                {"critical_frames": len(critical[str(round_number)])} if config.critical_weight != 1.0 else {}
            ),
            **({"escape_labels": len(escapes[str(round_number)])} if config.escape_labels else {}),
            "val_loss": fit.best_val_loss,
            **evaluation,
            "rollout_s": rollout_s,
            "round_s": time.perf_counter() - start,
        }
        for key, value in row.items():
            if isinstance(value, (int, float)):
                sb3_logger.record(f"dagger/{key}", value)
        sb3_logger.dump(step=round_number)
        state["rounds"].append(row)
        state["completed_round"] = round_number
        state["policy"] = str(round_dir)
        write_csv(out / ROUNDS_FILE, state["rounds"])
        run.save()
        bar.set_postfix_str(f"collisions {100 * row['collision_rate']:.1f}%, return {row['return_mean']:.2f}")
        bar.update(1)
        logger.log(
            logging.DEBUG if config.progress else logging.INFO,  # the bar shows it
            "round %d: beta %.2f, collisions %.1f%%, return %.2f, %.0f s",
            round_number,
            beta,
            100 * row["collision_rate"],
            row["return_mean"],
            row["round_s"],
        )
    bar.close()
    copy_policy(Path(state["policy"]), run.out)
    run.finish()
    return DAggerResult(out=run.out, rounds=state["rounds"])
