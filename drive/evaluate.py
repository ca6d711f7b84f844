"""`drive eval`: drive every policy on the same held-out seeds, measure the metric suite, write a report.

Each policy runs twice per seed where the autonomy mode asks for it: counting mode (the policy keeps
driving through every trigger) and takeover mode (a fallback expert drives for 6 s after a trigger, as
the safety driver of Bojarski et al. 2016 did). Finished parts are kept in the report's `.partial`
folder, so a killed evaluation resumes where it stopped; the report appears only when complete.
"""

from __future__ import annotations

import functools
import heapq
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

import drive
from drive.envs import CAMERA_FIELDS, ScenarioConfig
from drive.metrics import (
    HIGHER_IS_BETTER,
    MetricsConfig,
    autonomy_triggers,
    comfort_signals,
    episode_metrics,
    summarize_report,
    time_to_collision,
)
from drive.policies import Device, PolicySource, check_device, read_card, resolve_device, trained_settings
from drive.report import write_report
from drive.rollout import LOCKSTEP_ENVS, Backend, Episode, ExpertSource, run_episodes
from drive.runs import (
    EPISODES_TELL_AT,
    Progress,
    RunError,
    open_run,
    provenance,
    write_atomically,
    write_json,
)
from drive.seeding import SeedUse, scenario_seeds

logger = logging.getLogger(__name__)

AutonomyMode = Literal["counting", "takeover", "both"]
REFERENCE_DRIVER = "rule"  # progress is measured against it, as nuPlan measures against the expert route
SUMMARY_FILE = "summary.json"
EPISODES_FILE = "episodes.parquet"


@dataclass(frozen=True)
class EvalConfig:
    """Which policies to evaluate, on which held-out seeds, and where the report goes."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    policies: tuple[str, ...] = ("rule",)
    """Policies: expert names (rule, rule-far-lane, pursuit, planner, vi, idle, random), drive policy folders or SB3 zips; LABEL=PATH names one."""
    n_episodes: int = 2500
    """Held-out episodes per policy: 2,500 tell the rule expert's 0.6% collision rate from 1.4% at 80% power
    (2,425 by stats.episodes_to_separate); a measured 1% has a 95% interval of 0.7-1.5%."""
    first_seed: int = 0
    """Offset into the seed range (9,000,000 + offset for eval); every policy drives the same seeds."""
    seed_range: SeedUse = "eval"
    """eval (held-out seeds, for reports) or validation (for choosing checkpoints while training)."""
    out: Path = Path("reports/eval")
    """Report folder."""
    n_workers: int = 1
    """Worker processes running episodes; results do not depend on the count."""
    n_envs: int = LOCKSTEP_ENVS
    """Envs each worker steps in lockstep on the batched core; results do not depend on the count."""
    backend: Backend = "local"
    """Where episodes run: local (worker processes here) or ray (Ray tasks, local or on a cluster)."""
    ray_address: str | None = None
    """Ray cluster to join with --backend ray (e.g. auto or ray://HEAD:10001); unset starts a local Ray."""
    bucket_by: tuple[str, ...] = ()
    """Policies (labels) whose crashes group the seeds into the report's difficulty buckets; default the first."""
    autonomy_mode: AutonomyMode = "counting"
    """Autonomy: counting (policy keeps driving), takeover (a fallback drives 6 s after each trigger), or both.
    Takeover replays each episode with a supervisor and costs about 3 times as much as counting."""
    n_videos: int = 2
    """Worst episodes (by score) per policy rendered to MP4."""
    overwrite: bool = False
    """Replace an existing report at `out`."""
    reference_cache: Path | None = None
    """JSON file keeping the reference driver's distances per seed, shared by repeated evaluations (training)."""
    fail_below: dict[str, float] = field(default_factory=dict)
    """Gates: summary figures each policy must reach (e.g. {"score": 0.7}); the report says which failed."""
    fail_above: dict[str, float] = field(default_factory=dict)
    """Gates: summary figures no policy may exceed (e.g. {"collision_rate": 0.05})."""
    device: Device = "auto"
    """Where the policies' forward passes run: auto (a CUDA GPU where one is visible, else the CPU), cpu or
    cuda."""
    progress: bool = True
    """Show progress bars."""
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self) -> None:
        if not self.policies:
            raise ValueError("no policy to evaluate: pass --policy at least once")
        if len(set(self.policies)) != len(self.policies):
            raise ValueError("a policy is named twice: pass each --policy once")
        labels = [PolicySource(spec).label for spec in self.policies]
        twice = sorted({label for label in labels if labels.count(label) > 1})
        if twice:
            raise ValueError(
                f"two policies are labelled {', '.join(twice)}: name each with its own LABEL=PATH in --policy"
            )
        unknown = sorted(set(self.bucket_by) - set(labels))
        if unknown:
            raise ValueError(
                f"--bucket-by {', '.join(unknown)} names no policy of this evaluation: use one of {', '.join(labels)}"
            )
        for name in ("n_episodes", "n_workers", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.removeprefix('n_')} is {getattr(self, name)}: use at least 1")
        if self.n_videos < 0 or self.first_seed < 0:
            raise ValueError("videos and first seed must be >= 0")
        check_device(self.device)
        unknown = sorted((set(self.fail_below) | set(self.fail_above)) - GATE_METRICS)
        if unknown:
            raise ValueError(
                f"cannot gate on {', '.join(unknown)}: use one of {', '.join(sorted(GATE_METRICS))}"
            )

    @property
    def fallback(self) -> str:
        """Who takes over: the rule expert, or pursuit where the scenario's actions are continuous."""
        return "pursuit" if self.scenario.action == "continuous" else REFERENCE_DRIVER

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the one it continues."""
        return {
            "scenario": self.scenario.to_dict(),
            "policies": list(self.policies),
            "n_episodes": self.n_episodes,
            "first_seed": self.first_seed,
            "seed_range": self.seed_range,
            "autonomy_mode": self.autonomy_mode,
            "metrics": self.metrics.to_dict(),
            "drive_version": drive.__version__,
        }


@dataclass(frozen=True)
class EvalResult:
    out: Path
    summary: dict[str, Any]


class TakeoverSupervisor:
    """The safety driver of takeover mode: on a trigger, `fallback` drives for `hold_s`. One per episode."""

    # Triggers look back at most this far (stall needs 5 s, lane keeping 3 s, erratic lateral 10 s).
    lookback_s = 12.0

    def __init__(self, fallback: Any, hold_s: float, config: MetricsConfig) -> None:
        self.fallback, self.hold_s, self.config = fallback, hold_s, config
        # A frame's time to collision depends on that frame alone and recorded frames do not change, so each
        # is computed once, not again at every step whose look-back window holds it.
        self._ttc = np.empty(0)

    def triggered(self, frames: dict[str, np.ndarray], dt_s: float, since_frame: int) -> bool:
        n_frames = len(frames["t_s"])
        if since_frame >= n_frames:
            return False
        start = max(0, since_frame - int(self.lookback_s / dt_s))
        if len(self._ttc) < n_frames:
            new = {name: values[len(self._ttc) :] for name, values in frames.items()}
            self._ttc = np.concatenate([self._ttc, time_to_collision(new, self.config)])
        window = {name: values[start:] for name, values in frames.items()}
        since_t = frames["t_s"][since_frame]
        triggers = autonomy_triggers(window, dt_s, self.config, ttc=self._ttc[start:n_frames])
        return any(t >= since_t for t, _ in triggers)


@dataclass(frozen=True)
class TakeoverSource:
    fallback: str
    config: MetricsConfig

    def build(self, scenario: ScenarioConfig, env: Any, seed: int) -> TakeoverSupervisor:
        return TakeoverSupervisor(
            ExpertSource(self.fallback).build(scenario, env, seed), self.config.intervention_s, self.config
        )


def _episodes(
    config: EvalConfig,
    source: Any,
    seeds: list[int],
    desc: str,
    scenario: ScenarioConfig | None = None,
    supervisor: Any = None,
    summarize: Any = None,
) -> Iterator[Episode]:
    bar = Progress(
        total=len(seeds),
        desc=desc,
        unit="ep",
        disable=not config.progress,
        dynamic_ncols=True,
        tell_at=EPISODES_TELL_AT,
    )
    try:
        yield from run_episodes(
            scenario or config.scenario,
            source,
            seeds,
            n_workers=config.n_workers,
            num_envs=config.n_envs,
            supervisor=supervisor,
            on_episode=lambda _: bar.update(1),
            backend=config.backend,
            ray_address=config.ray_address,
            summarize=summarize,
        )
    finally:
        bar.close()


def _reference_distances(config: EvalConfig, seeds: list[int], work: Path) -> dict[int, float]:
    """Distance the reference driver covers on each seed (on discrete actions, so any scenario can use it)."""
    cache = work / "reference.json"
    if cache.is_file():
        return {int(k): v for k, v in json.loads(cache.read_text()).items()}
    shared: dict[int, float] = {}
    if config.reference_cache is not None and Path(config.reference_cache).is_file():
        shared = {int(k): v for k, v in json.loads(Path(config.reference_cache).read_text()).items()}
    missing = [s for s in seeds if s not in shared]
    scenario = config.scenario.with_kinematics(action="discrete")
    shared.update(
        {
            episode.seed: float(episode.frames["ds_m"].sum())
            for episode in _episodes(
                config, ExpertSource(REFERENCE_DRIVER), missing, f"reference ({REFERENCE_DRIVER})", scenario
            )
        }
        if missing
        else {}
    )
    if config.reference_cache is not None and missing:
        write_json(Path(config.reference_cache), {str(k): v for k, v in sorted(shared.items())})
    distances = {s: shared[s] for s in seeds}
    write_json(cache, {str(k): v for k, v in distances.items()})
    return distances


def scenario_for(scenario: ScenarioConfig, spec: str) -> ScenarioConfig:
    """The scenario `spec` drives in: `scenario`, seen through the policy's own observation (and camera) where
    its model card names another one; experts see any. The cores simulate the same world, so every policy of a
    report meets the same traffic on each seed."""
    source = PolicySource(spec)
    if source.is_expert:
        return scenario
    observation = (read_card(Path(source.path)).get("scenario") or {}).get(
        "observation", scenario.observation
    )
    if observation == scenario.observation:
        return scenario
    if observation == "kinematics":
        return scenario.with_kinematics(sim="auto")
    camera = {k: v for k, v in trained_settings(Path(source.path)).items() if k in CAMERA_FIELDS}
    return scenario.replace(observation="image", sim="auto", **camera)


def _evaluate_part(
    config: EvalConfig,
    spec: str,
    label: str,
    mode: str,
    seeds: list[int],
    references: dict[int, float],
    work: Path,
) -> list[dict[str, Any]]:
    """Rows of one policy in one mode; kept frames of its worst and first episodes go under work/frames."""
    part = work / f"rows-{label}-{mode}.json"
    if part.is_file():
        return json.loads(part.read_text())
    supervisor = TakeoverSource(config.fallback, config.metrics) if mode == "takeover" else None
    rows: list[dict[str, Any]] = []
    worst: list[tuple[float, int, Episode]] = []  # max-heap on badness via negative score
    # The metrics are computed where each episode ran, beside the simulation (in the workers).
    summarize = functools.partial(
        _metrics_row,
        duration_s=config.scenario.episode_duration_s,
        references=references,
        config=config.metrics,
    )
    episodes = _episodes(
        config,
        PolicySource(spec, config.device),
        seeds,
        f"{label} ({mode})",
        scenario=scenario_for(config.scenario, spec),
        supervisor=supervisor,
        summarize=summarize,
    )
    for episode in episodes:
        row = {
            "policy": label,
            "mode": mode,
            "seed": episode.seed,
            "steps": len(episode),
            "fallback_share": float(episode.fallback_acted.mean()),
            **episode.summary,
        }
        rows.append(row)
        if mode == "counting":
            if episode.seed == seeds[0]:
                _save_frames(work / "frames" / f"{label}-{episode.seed}.npz", episode, config.metrics)
            heapq.heappush(worst, (-row["score"], -episode.seed, episode))
            if len(worst) > config.n_videos:
                heapq.heappop(worst)  # drops the best of the kept ones
    for _, _, episode in worst:
        _save_frames(work / "frames" / f"{label}-{episode.seed}.npz", episode, config.metrics)
    write_json(part, rows)
    return rows


def _metrics_row(
    episode: Episode, *, duration_s: float | None, references: dict[int, float], config: MetricsConfig
) -> dict[str, Any]:
    return episode_metrics(
        episode.frames,
        episode.frame_dt_s,
        episode_duration_s=duration_s,
        episode_return=episode.episode_return,
        reference_distance_m=references.get(episode.seed),
        config=config,
    )


def _save_frames(path: Path, episode: Episode, metrics: MetricsConfig) -> None:
    """The time series a report plots for one episode: frames, box TTC and the comfort signals."""
    path.parent.mkdir(parents=True, exist_ok=True)
    signals = comfort_signals(episode.frames, metrics)
    arrays: dict[str, Any] = {**episode.frames, "ttc_s": time_to_collision(episode.frames, metrics)}
    arrays.update({f"comfort_{k}": v for k, v in signals.items()})
    write_atomically(path, lambda partial: np.savez_compressed(partial, **arrays))


def evaluate(config: EvalConfig) -> EvalResult:
    """Run the evaluation and write the report folder (see `drive.report.write_report`)."""
    for spec in config.policies:
        PolicySource(spec).validate(scenario_for(config.scenario, spec))
    run = open_run(
        config.out,
        "eval",
        config.identity(),
        defaults=EvalConfig().identity(),
        overwrite=config.overwrite,
        staged=True,
        marker=SUMMARY_FILE,
        inputs=tuple(Path(PolicySource(s).path) for s in config.policies if not PolicySource(s).is_expert),
        what="a report",
    )
    if run.resumed:
        logger.info("resuming the unfinished evaluation in %s", run.work)
    work = run.work
    config = replace(config, device=resolve_device(config.device))  # once, not per policy and mode
    seeds = scenario_seeds(config.seed_range, config.first_seed, config.n_episodes)
    start, elapsed_before = time.monotonic(), float(run.state.get("elapsed_s", 0.0))
    modes = ["counting", "takeover"] if config.autonomy_mode == "both" else [config.autonomy_mode]
    labels = {spec: PolicySource(spec).label for spec in config.policies}
    reference = next((s for s in config.policies if PolicySource(s).path == REFERENCE_DRIVER), None)
    if reference is not None and "counting" in modes and config.scenario.action == "discrete":
        # The reference driver is being evaluated anyway: its own run gives the distances (its progress
        # ratio is 1 either way), which saves a third of the simulation.
        rows = _evaluate_part(config, reference, labels[reference], "counting", seeds, {}, work)
        references = {row["seed"]: row["distance_m"] for row in rows}
    else:
        references = _reference_distances(config, seeds, work)
    parts: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for spec in config.policies:
        for mode in modes:
            parts.setdefault(labels[spec], {})[mode] = _evaluate_part(
                config, spec, labels[spec], mode, seeds, references, work
            )
            # The time so far, kept with the finished parts, so a resumed evaluation reports the whole run's.
            run.state["elapsed_s"] = elapsed_before + time.monotonic() - start
            run.save()
    meta = {
        "scenario": config.scenario.name,
        "scenario_config": config.scenario.resolved(),
        "seeds": [seeds[0], seeds[-1]],
        "autonomy_mode": config.autonomy_mode,
        "fallback": config.fallback,
        "reference_driver": REFERENCE_DRIVER,
        "policy_specs": {labels[s]: s for s in config.policies},
        "observations": {labels[s]: scenario_for(config.scenario, s).observation for s in config.policies},
        "metrics_config": config.metrics.to_dict(),
        **provenance(),
        "elapsed_s": elapsed_before + time.monotonic() - start,
    }
    summary = summarize_report(meta, parts, config.metrics, bucket_by=config.bucket_by or None)
    summary["gates"] = {
        "below": config.fail_below,
        "above": config.fail_above,
        "failed": check_gates(summary, config.fail_below, config.fail_above),
    }
    rows = [row for modes_rows in parts.values() for mode_rows in modes_rows.values() for row in mode_rows]
    videos = _render_worst(config, labels, parts, work)
    write_report(work, summary, rows, videos)
    (work / "reference.json").unlink(missing_ok=True)
    for part in work.glob("rows-*.json"):
        part.unlink()
    run.finish()
    # Validation evaluations are a training's own: its bar shows their figures.
    logger.log(
        logging.DEBUG if config.seed_range == "validation" else logging.INFO,
        "evaluated %d %s on %d seeds in %.0f s",
        len(config.policies),
        "policy" if len(config.policies) == 1 else "policies",
        len(seeds),
        time.monotonic() - start,
    )
    return EvalResult(out=run.out, summary=summary)


# Figures of a validation row, each with its 95% interval as NAME_ci_low and NAME_ci_high.
ROW_FIGURES = ("collision_rate", "return_mean", "score", "mean_speed_mps")


def validation_row(
    scenario: ScenarioConfig,
    policy: Path,
    *,
    n_episodes: int,
    n_workers: int,
    reference_cache: Path,
    report: str = "eval",
    n_envs: int = LOCKSTEP_ENVS,
    backend: Backend = "local",
    ray_address: str | None = None,
) -> dict[str, float]:
    """Evaluate a checkpoint (a policy folder) on the first `n_episodes` validation seeds, counting mode, no videos,
    as training does to choose checkpoints; the report goes to `policy/report`. Returns ROW_FIGURES and their
    intervals as one flat row."""
    summary = evaluate(
        EvalConfig(
            scenario=scenario,
            policies=(str(policy),),
            n_episodes=n_episodes,
            out=Path(policy) / report,
            n_workers=n_workers,
            n_envs=n_envs,
            autonomy_mode="counting",
            n_videos=0,
            seed_range="validation",
            overwrite=True,
            progress=False,
            backend=backend,
            ray_address=ray_address,
            reference_cache=reference_cache,
        )
    ).summary["policies"][Path(policy).name]
    row: dict[str, float] = {}
    for name in ROW_FIGURES:
        row[name] = summary[name]
        row[f"{name}_ci_low"], row[f"{name}_ci_high"] = summary[f"{name}_ci"]
    return row


# ------------------------------------------------------------------------------------------------ video


def video_episode(config: EvalConfig, spec: str, seed: int, mode: str) -> Episode:
    """The evaluated episode of `spec` on `seed` in `mode`, driven again through the one episode loop with the
    same supervisor and rendered frame by frame; rendering changes nothing in the simulation."""
    supervisor = TakeoverSource(config.fallback, config.metrics) if mode == "takeover" else None
    source = PolicySource(spec, resolve_device(config.device))
    scenario = scenario_for(config.scenario, spec)
    return next(run_episodes(scenario, source, [seed], supervisor=supervisor, render=True))


def _write_h264(images: tuple[np.ndarray, ...], fps: int, path: Path) -> None:
    """H.264 in MP4 (yuv420p, index at the front), which browsers and players open, through PyAV's libx264."""
    import av

    height, width = images[0].shape[:2]
    height, width = height - height % 2, width - width % 2  # 4:2:0 chroma needs even sides
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for image in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:height, :width]), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def write_video(images: tuple[np.ndarray, ...], fps: int, path: Path) -> Path:
    """Write RGB frames as an H.264 MP4 at `path` (suffix .mp4), atomically; returns the file."""
    target = path.with_suffix(".mp4")
    write_atomically(target, functools.partial(_write_h264, images, fps))
    return target


def _render_worst(
    config: EvalConfig, labels: dict[str, str], parts: dict[str, Any], work: Path
) -> dict[str, list[dict[str, Any]]]:
    """Videos of each policy's worst episodes by score: label -> [{seed, score, collision, mp4}]."""
    videos: dict[str, list[dict[str, Any]]] = {}
    if config.n_videos == 0:
        return videos
    for spec, label in labels.items():
        mode = "counting" if "counting" in parts[label] else "takeover"
        worst = sorted(parts[label][mode], key=lambda r: (r["score"], r["seed"]))[: config.n_videos]
        videos[label] = []
        for row in worst:
            target = work / "videos" / f"{label}-{row['seed']}"
            target.parent.mkdir(parents=True, exist_ok=True)
            if not target.with_suffix(".mp4").exists():
                episode = video_episode(config, spec, row["seed"], mode)
                if len(episode) != row["steps"] or episode.episode_return != row["return"]:
                    raise RuntimeError(
                        f"{label} on seed {row['seed']} drove differently when rendered ({len(episode)} "
                        f"steps, return {episode.episode_return}; evaluated: {row['steps']}, {row['return']})"
                    )
                write_video(episode.images, config.scenario.effective_simulation_frequency_hz, target)
            videos[label].append(
                {
                    "seed": row["seed"],
                    "score": row["score"],
                    "collision": row["collision"],
                    "mp4": f"videos/{target.name}.mp4",
                }
            )
    return videos


def watch(
    scenario: ScenarioConfig,
    spec: str,
    seeds: list[int],
    out: Path,
    *,
    window: bool = False,
    device: str = "cpu",
    overwrite: bool = False,
) -> list[tuple[Episode, Path]]:
    """Drive `spec` on each seed, rendered, and write each episode to `out/LABEL-SEED.mp4` (as rl-zoo3's
    `enjoy` shows a policy); with `window`, show every episode in a pygame window as well. Each video is
    written whole or not at all; one already there is kept unless `overwrite`."""
    source = PolicySource(spec, resolve_device(device))
    fps = scenario.effective_simulation_frequency_hz
    targets = {seed: Path(out) / f"{source.label}-{seed}" for seed in seeds}
    there = [str(t.with_suffix(".mp4")) for t in targets.values() if t.with_suffix(".mp4").exists()]
    if there and not overwrite:
        raise RunError(f"{there[0]} already exists: pass --overwrite to replace it, or choose another --out")
    shown = []
    Path(out).mkdir(parents=True, exist_ok=True)
    for episode in run_episodes(scenario, source, seeds, render=True):
        if window:
            _show(episode.images, fps, f"drive watch: {source.label}, seed {episode.seed}")
        shown.append((episode, write_video(episode.images, fps, targets[episode.seed])))
    return shown


def _show(images: tuple[np.ndarray, ...], fps: int, title: str) -> None:
    """Play RGB frames in a window (pygame, which highway-env renders with)."""
    import pygame

    pygame.display.init()
    try:
        height, width = images[0].shape[:2]
        screen = pygame.display.set_mode((width, height))
        pygame.display.set_caption(title)
        clock = pygame.time.Clock()
        for image in images:
            if any(event.type == pygame.QUIT for event in pygame.event.get()):
                return
            screen.blit(pygame.surfarray.make_surface(image.swapaxes(0, 1)), (0, 0))
            pygame.display.flip()
            clock.tick(fps)
    finally:
        pygame.display.quit()


# summary.json numbers a gate can test.
GATE_METRICS: set[str] = set(HIGHER_IS_BETTER) | {
    "interventions",
    "km_per_intervention",
    "distance_km",
    "takeover_collision_rate",
}


def check_gates(summary: dict[str, Any], below: dict[str, float], above: dict[str, float]) -> list[str]:
    """Failed gates as one line each: `--fail-below score=0.8` fails when a policy's score is under 0.8."""
    failures = []
    for label, values in summary["policies"].items():
        for metric, bound in below.items():
            value = values.get(metric)
            if value is None or value < bound:
                failures.append(f"{label}: {metric} = {value} is below {bound}")
        for metric, bound in above.items():
            value = values.get(metric)
            if value is None or value > bound:
                failures.append(f"{label}: {metric} = {value} is above {bound}")
    return failures
