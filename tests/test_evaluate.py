"""`drive eval` and `drive report compare` through the real console script, on small settings."""

import html
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drive.report import TABLE

DRIVE = [sys.executable, "-m", "drive"]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
# Both autonomy modes (the default is counting alone): the report's takeover figures are tested too.
SMALL = [
    "--scenario",
    "highway-fast",
    "--episodes",
    "8",
    "--videos",
    "1",
    "--autonomy-mode",
    "both",
    "--no-progress",
]


def run(*args: str, check_rc: int | None = 0) -> subprocess.CompletedProcess:
    result = subprocess.run([*DRIVE, *args], capture_output=True, text=True, env=ENV, timeout=600)
    if check_rc is not None:
        assert result.returncode == check_rc, result.stdout + result.stderr
    return result


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "report"
    run(
        "eval",
        "--policy",
        "rule",
        "--policy",
        "idle",
        "--policy",
        "random",
        *SMALL,
        "--workers",
        "2",
        "--out",
        str(out),
    )
    return out


def test_eval_writes_every_output(report):
    for name in ("episodes.csv", "episodes.parquet", "summary.json", "summary.md", "report.html"):
        assert (report / name).is_file(), name
    summary = json.loads((report / "summary.json").read_text())
    assert summary["scenario"] == "highway-fast"
    assert summary["seeds"] == [9_000_000, 9_000_007]
    rule = summary["policies"]["rule"]
    for key in (
        "episodes",
        "collision_rate",
        "collision_rate_ci",
        "at_fault_collision_rate",
        "return_mean",
        "return_mean_ci",
        "mean_speed_mps",
        "score",
        "score_ci",
        "autonomy_pct",
        "autonomy_takeover_pct",
        "comfort_pct",
    ):
        assert key in rule, key
    assert rule["episodes"] == 8
    table = pd.read_parquet(report / "episodes.parquet")
    assert len(table) == 3 * 2 * 8  # three policies, counting and takeover, eight seeds
    assert set(table["seed"]) == set(range(9_000_000, 9_000_008))
    videos = list((report / "videos").glob("*.mp4"))
    assert len(videos) == 3 and all(v.stat().st_size > 1000 for v in videos)


def test_rule_lands_in_sane_ranges_and_idle_and_random_score_worse(report):
    policies = json.loads((report / "summary.json").read_text())["policies"]
    rule = policies["rule"]
    assert rule["collision_rate"] <= 0.25
    assert 18.0 <= rule["mean_speed_mps"] <= 30.0
    assert rule["score"] >= 0.5 and rule["autonomy_pct"] >= 50.0
    for worse in ("idle", "random"):
        assert policies[worse]["score"] < rule["score"] - 0.2
        assert policies[worse]["return_mean"] < rule["return_mean"]
    # The rule overtakes (about 5 lane changes per km on highway-fast, as often per km as random, which crashes
    # within seconds); idle never changes lane, so the metric must tell the two apart.
    assert policies["idle"]["lane_changes_per_km"] == 0.0
    assert 1.0 < rule["lane_changes_per_km"] < 12.0


def test_takeover_mode_hands_control_to_the_fallback(report):
    table = pd.read_parquet(report / "episodes.parquet")
    idle = table[(table["policy"] == "idle") & (table["mode"] == "takeover")]
    assert idle["fallback_share"].max() > 0.0
    counting = table[(table["policy"] == "idle") & (table["mode"] == "counting")]
    assert counting["fallback_share"].max() == 0.0


def test_a_takeover_video_shows_the_evaluated_episode(report, tmp_path):
    import av

    from drive.envs import ScenarioConfig
    from drive.evaluate import EvalConfig, TakeoverSource, video_episode, write_video
    from drive.policies import PolicySource
    from drive.rollout import run_episodes

    table = pd.read_parquet(report / "episodes.parquet")
    taken_over = table[
        (table["policy"] == "idle") & (table["mode"] == "takeover") & (table["fallback_share"] > 0)
    ].iloc[0]
    config = EvalConfig(scenario=ScenarioConfig(name="highway-fast"), policies=("idle",))
    seed = int(taken_over["seed"])
    shown = video_episode(config, "idle", seed, "takeover")
    evaluated = next(
        run_episodes(
            config.scenario,
            PolicySource("idle"),
            [seed],
            supervisor=TakeoverSource(config.fallback, config.metrics),
        )
    )
    alone = next(run_episodes(config.scenario, PolicySource("idle"), [seed]))
    assert shown.fallback_acted.any() and np.array_equal(shown.fallback_acted, evaluated.fallback_acted)
    assert np.array_equal(shown.actions, evaluated.actions) and np.array_equal(
        shown.rewards, evaluated.rewards
    )
    assert len(shown) == taken_over["steps"] and shown.episode_return == pytest.approx(
        taken_over["return"], abs=1e-9
    )
    assert not np.array_equal(shown.actions, alone.actions[: len(shown.actions)]) or len(shown) != len(alone)
    # One image per simulation frame of the evaluated episode, and the video holds them all.
    assert len(shown.images) == len(evaluated.frames["t_s"]) or evaluated.crashed
    written = write_video(shown.images, config.scenario.effective_simulation_frequency_hz, tmp_path / "idle")
    # H.264 in yuv420p, the MP4 that browsers play; every frame in it.
    with av.open(str(written)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
        assert sum(1 for _ in container.decode(stream)) == len(shown.images)


def test_watch_renders_the_episodes_the_report_scored(report, tmp_path):
    import av

    result = run("watch", "--policy", "rule", "--episodes", "2", "--first-seed", "1", "--out", str(tmp_path))
    table = pd.read_parquet(report / "episodes.parquet")
    scored = table[(table["policy"] == "rule") & (table["mode"] == "counting")].set_index("seed")
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 2
    for seed, line in zip((9_000_001, 9_000_002), lines):
        video = tmp_path / f"rule-{seed}.mp4"
        assert line.startswith(f"{video}: seed {seed}, {scored.loc[seed, 'steps']} steps")
        assert f"return {scored.loc[seed, 'return']:.2f}" in line
        with av.open(str(video)) as container:
            assert container.streams.video[0].codec_context.name == "h264"


def test_watch_keeps_the_videos_it_finds_unless_told_to_replace_them(tmp_path):
    watch = ["watch", "--policy", "idle", "--episodes", "1", "--out", str(tmp_path)]
    run(*watch)
    video = tmp_path / "idle-9000000.mp4"
    video.write_bytes(b"a video of somebody else's")
    again = run(*watch, check_rc=2)
    assert again.stderr.strip() == (
        f"drive watch: error: {video} already exists: pass --overwrite to replace it, or choose another --out"
    )
    assert video.read_bytes() == b"a video of somebody else's"
    run(*watch, "--overwrite")
    assert video.read_bytes()[4:8] == b"ftyp"  # an MP4 again
    assert sorted(p.name for p in tmp_path.iterdir()) == ["idle-9000000.mp4"]  # no temporary left beside it


def _rows(folder: Path, policy: str) -> pd.DataFrame:
    table = pd.read_parquet(folder / "episodes.parquet")
    return table[table["policy"] == policy].reset_index(drop=True)


def test_same_seeds_give_the_same_episodes(report, tmp_path):
    # One worker here, two for the fixture: the random policy's draws and the traffic must not depend on it.
    again = tmp_path / "again"
    run("eval", "--policy", "random", *SMALL, "--workers", "1", "--videos", "0", "--out", str(again))
    pd.testing.assert_frame_equal(_rows(report, "random"), _rows(again, "random"))


def test_gates_exit_nonzero_when_they_fail(tmp_path):
    out = tmp_path / "gated"
    quick = [*SMALL, "--episodes", "3", "--autonomy-mode", "counting", "--videos", "0", "--out", str(out)]
    result = run("eval", "--policy", "idle", *quick, "--fail-above", "collision_rate=0.01", check_rc=3)
    assert "gate failed: idle: collision_rate" in result.stderr
    # The report opens with the same verdict.
    assert "Gates failed: idle: collision_rate" in (out / "summary.md").read_text()
    assert "Gates failed: idle: collision_rate" in (out / "report.html").read_text()
    result = run("eval", "--policy", "idle", *quick, "--overwrite", "--fail-below", "collision_rate=0.0")
    assert "gate failed" not in result.stderr
    assert "Every policy passed its gates (collision_rate >= 0.0)." in (out / "summary.md").read_text()


def test_the_report_opens_with_a_verdict_in_percent_with_every_metric_defined(report):
    from drive.report import SHARES

    summary = json.loads((report / "summary.json").read_text())
    rule = summary["policies"]["rule"]
    text = (report / "summary.md").read_text()
    lines = text.splitlines()
    assert lines[2].startswith("Safest: ") and lines[3].startswith("Best score: ") and "No gates" in lines[4]
    # Shares in percent, and the episodes row inside the table.
    low, high = rule["collision_rate_ci"]
    row = next(line for line in lines if line.startswith("| collision rate |"))
    assert f"| {100 * rule['collision_rate']:.1f}% [{100 * low:.1f}, {100 * high:.1f}]" in row
    table = [line for line in lines if line.startswith("| ")]
    assert table[0].startswith("| metric |") and table[1].startswith("| episodes | 8 |")
    assert {"collision_rate", "ttc_pass_rate", "tailgating_share"} <= SHARES
    page = (report / "report.html").read_text()
    for _, label, _, definition in TABLE:  # every metric has a one-line definition beside its label
        assert definition and f"<th title='{html.escape(definition)}'>{html.escape(label)}</th>" in page
    assert "ttc_pass_rate" not in page.split("<h2>Thresholds used</h2>")[0]  # no raw keys before the config
    # idle crashes far more than rule: its comfort is not judged against rule's.
    idle = summary["policies"]["idle"]
    if idle["collision_rate_ci"][0] > rule["collision_rate_ci"][1]:
        assert "○" in next(line for line in lines if line.startswith("| graded comfort |"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--policy", "no/such/policy"], "neither an expert"),
        (["--policy", "rule", "--episodes", "0"], "episodes is 0"),
        (["--policy", "rule", "--fail-above", "crashiness=0.1"], "cannot gate on crashiness"),
        (["--policy", "rule", "--fail-above", "collision_rate"], "is not METRIC=NUMBER"),
        (["--policy", "pursuit", "--action", "discrete"], "pursuit"),
    ],
)
def test_bad_input_gives_one_line_errors(args, message, tmp_path):
    result = run("eval", *args, "--out", str(tmp_path / "r"), check_rc=2)
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "r").exists()


def test_a_policy_whose_spaces_do_not_fit_is_named(tmp_path):
    from stable_baselines3 import PPO

    from drive.envs import ScenarioConfig, make_env

    env = make_env(ScenarioConfig(name="highway-fast", action="continuous"))
    PPO("MlpPolicy", env, n_steps=8, batch_size=8).save(tmp_path / "continuous.zip")
    result = run(
        "eval",
        "--policy",
        str(tmp_path / "continuous.zip"),
        "--action",
        "discrete",
        "--out",
        str(tmp_path / "r"),
        check_rc=2,
    )
    assert "action space" in result.stderr and "Box" in result.stderr and "Discrete" in result.stderr


def test_compare_merges_reports_on_the_same_seeds(report, tmp_path):
    other = tmp_path / "other"
    run(
        "eval",
        "--policy",
        "rule",
        *SMALL,
        "--autonomy-mode",
        "counting",
        "--videos",
        "0",
        "--out",
        str(other),
    )
    merged = tmp_path / "merged"
    run("report", "compare", str(report), str(other), "--out", str(merged))
    summary = json.loads((merged / "summary.json").read_text())
    assert list(summary["policies"]) == ["rule", "idle", "random", "rule'"]
    assert summary["policies"]["rule'"]["score"] == summary["policies"]["rule"]["score"]
    assert (merged / "report.html").is_file()
    shifted = tmp_path / "shifted"
    run(
        "eval",
        "--policy",
        "rule",
        *SMALL,
        "--episodes",
        "2",
        "--autonomy-mode",
        "counting",
        "--videos",
        "0",
        "--first-seed",
        "100",
        "--out",
        str(shifted),
    )
    result = run("report", "compare", str(report), str(shifted), "--out", str(tmp_path / "bad"), check_rc=2)
    assert "differ in seeds" in result.stderr


def test_a_killed_evaluation_resumes(report, tmp_path):
    out = tmp_path / "killed"
    args = [
        *DRIVE,
        "eval",
        "--policy",
        "rule",
        "--policy",
        "idle",
        *SMALL,
        "--videos",
        "0",
        "--out",
        str(out),
    ]
    process = subprocess.Popen(
        args, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    work = tmp_path / ".killed.partial"
    state = work / "eval-state.json"
    deadline = time.monotonic() + 300
    while not (state.is_file() and "elapsed_s" in state.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert list(work.glob("rows-rule-*.json")) and not out.exists()
    elapsed_before_kill = json.loads(state.read_text())["elapsed_s"]
    result = run("eval", "--policy", "rule", "--policy", "idle", *SMALL, "--videos", "0", "--out", str(out))
    assert "resuming" in result.stderr
    for policy in ("rule", "idle"):  # the same episodes as the uninterrupted fixture run
        pd.testing.assert_frame_equal(_rows(out, policy), _rows(report, policy))
    assert not work.exists()
    # The report's time covers the whole evaluation, the part before the kill included.
    assert json.loads((out / "summary.json").read_text())["elapsed_s"] > elapsed_before_kill > 0


def _browser() -> str | None:
    return next(
        (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None
    )


def test_html_report_renders_in_a_real_browser(report):
    browser = _browser()
    if browser is None:
        pytest.skip(
            "no Chromium: install it with `apt-get install chromium` (.ci/run does) to check the HTML report"
        )
    dom = subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=10000",
            "--dump-dom",
            (report / "report.html").as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    ).stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attributes = dict(re.findall(r'data-([\w-]+)="(\d+)"', body.group(1)))
    assert int(attributes["images-total"]) >= 4
    assert attributes["images-ok"] == attributes["images-total"], "an image did not decode"
    assert int(attributes["table-rows"]) == len(TABLE) + 1
    assert int(attributes["videos-total"]) == 3
    assert attributes["videos-ok"] == attributes["videos-total"], "a video did not play"


@pytest.mark.parametrize(
    "policies",
    [
        # One report for the policies that decide at the same rate, so one process loads them all.
        ("highway-fast-bc", "highway-fast-dagger", "highway-fast-ppo-ft"),
        ("highway-fast-sac-ft",),
        ("highway-fast-image-dagger",),
    ],
)
def test_reference_policies_evaluate_after_install(policies, tmp_path):
    root = Path(__file__).resolve().parents[1]
    result = run(
        "eval",
        *(f"--policy={root / 'policies' / name}" for name in policies),
        "--episodes",
        "2",
        "--duration",
        "10",  # loading and driving is the claim; a whole episode of camera frames adds a minute
        "--autonomy-mode",
        "counting",
        "--videos",
        "0",
        "--no-progress",
        "--out",
        str(tmp_path / "r"),
    )
    assert all(f"{name}: collisions" in result.stdout for name in policies)


@pytest.fixture(scope="module")
def image_policy(tmp_path_factory) -> Path:
    """An untrained PilotNet policy seeing through a camera other than the default."""
    from drive.envs import ScenarioConfig, make_env
    from drive.policies import model_card, new_model, save_policy

    scenario = ScenarioConfig(observation="image", image_size_px=(160, 64), image_ego_x=0.2)
    model = new_model(scenario, "ppo", make_env(scenario), seed=0)
    out = tmp_path_factory.mktemp("image") / "image-policy"
    save_policy(model, out, model_card("bc", model, scenario, "ppo", "pilotnet"))
    return out


def test_image_and_kinematics_policies_share_one_report(image_policy, tmp_path):
    """Each policy sees its own observation on the same seeds; the image policy its own camera."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "r"
    run("eval", "--policy", "rule", "--policy", str(root / "policies/highway-fast-bc"),
        "--policy", f"camera={image_policy}", "--episodes", "2", "--duration", "6", "--videos", "1",
        "--no-progress", "--out", str(out))  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["observations"] == {
        "rule": "kinematics",
        "highway-fast-bc": "kinematics",
        "camera": "image",
    }
    assert set(summary["policies"]) == {"rule", "highway-fast-bc", "camera"}
    episodes = pd.read_parquet(out / "episodes.parquet")
    assert sorted(episodes.groupby("policy")["seed"].apply(tuple).unique()) == [(9_000_000, 9_000_001)]


def test_an_image_policy_keeps_its_camera(image_policy, tmp_path):
    run("eval", "--policy", str(image_policy), "--episodes", "1", "--duration", "2", "--videos", "0",
        "--no-progress", "--out", str(tmp_path / "r"))  # fmt: skip
    result = run("eval", "--policy", str(image_policy), "--image-size", "128x64", "--out", str(tmp_path / "s"),
                 check_rc=2)  # fmt: skip
    assert "image_size_px (160, 64) (here (128, 64))" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_policy_keeps_its_decision_rate_and_set_points(tmp_path):
    """A policy trained deciding 5 times a second with its own set-points is evaluated so by default: the
    command takes them from its card, and other ones are a one-line error."""
    from drive.envs import ScenarioConfig, make_env
    from drive.policies import model_card, new_model, save_policy

    scenario = ScenarioConfig(policy_frequency_hz=5, target_speeds_mps=(10.0, 20.0, 30.0))
    model = new_model(scenario, "ppo", make_env(scenario), seed=0)
    policy = tmp_path / "five-hz"
    save_policy(model, policy, model_card("bc", model, scenario, "ppo", "mlp"))
    run("eval", "--policy", "rule", "--policy", str(policy), "--episodes", "1", "--duration", "2", "--videos", "0",
        "--no-progress", "--out", str(tmp_path / "r"))  # fmt: skip
    recorded = json.loads((tmp_path / "r" / "summary.json").read_text())["scenario_config"]
    assert recorded["policy_frequency"] == 5 and recorded["action"]["target_speeds"] == [10.0, 20.0, 30.0]
    for flags, expected in (
        (("--policy-frequency", "1"), "trained deciding at 5 Hz (here 1 Hz)"),
        (("--target-speeds", "20,25,30"), "set-points 10,20,30 m/s (here 20,25,30)"),
    ):
        result = run("eval", "--policy", str(policy), *flags, "--out", str(tmp_path / "s"), check_rc=2)
        assert expected in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_the_reference_image_policy_has_not_collapsed_onto_one_action(tmp_path):
    """The shipped camera policy finds the rule's decisions on frames of seeds its data never held, not only
    IDLE (its frames are 89% IDLE): image BC once predicted the majority action whatever it saw."""
    from drive.collect import CollectConfig, collect
    from drive.dataset import load_demonstrations
    from drive.envs import META_ACTIONS, ScenarioConfig
    from drive.policies import load_model, read_card

    policy = Path(__file__).resolve().parents[1] / "policies/highway-fast-image-dagger"
    scenario = ScenarioConfig.from_dict({**read_card(policy)["scenario"], "sim": "batch"})
    frames = tmp_path / "frames"
    collect(
        CollectConfig(
            scenario=scenario, expert="rule", n_episodes=20, seed=50_000, out=frames, progress=False
        )
    )
    demos = load_demonstrations(frames)
    predicted, _ = load_model(policy).predict(demos.observations, deterministic=True)
    recall = {
        name: float(np.mean(predicted[demos.actions == a] == a))
        for a, name in enumerate(META_ACTIONS)
        if np.any(demos.actions == a)
    }
    # Measured: LANE_LEFT 0.53, LANE_RIGHT 0.70, FASTER 0.75, SLOWER 0.33 (its prior correction trades recall of
    # the rare actions for IDLE's 0.94); the image BC that crashed in 94% of episodes, 0.27, 0.21, 0.77 and 0.03
    # (docs/RESULTS.md, "The camera that reads the lanes").
    assert recall.keys() == set(META_ACTIONS), recall
    assert min(recall[name] for name in META_ACTIONS if name != "IDLE") > 0.3, recall


def test_paired_tests_pair_reports_only_on_the_episodes_they_share(tmp_path):
    """`tools/paired_tests.py --also` pairs policies of two reports, and refuses a policy that drove other
    episodes in the other report (other seeds or settings)."""
    seeds = np.arange(40)

    def report(name: str, policies: dict[str, np.ndarray]) -> Path:
        rows = [
            {
                "policy": label,
                "mode": "counting",
                "seed": int(s),
                "collision": bool(c),
                "return": 20.0 + s % 3,
            }
            for label, crashes in policies.items()
            for s, c in zip(seeds, crashes)
        ]
        (tmp_path / name).mkdir()
        pd.DataFrame(rows).to_parquet(tmp_path / name / "episodes.parquet")
        return tmp_path / name

    rule = seeds < 2
    new = report("new", {"rule": rule, "a": seeds < 12})
    old = report("old", {"rule": rule, "b": seeds < 4})
    other = report("other", {"rule": seeds < 3})
    tool = [sys.executable, str(Path(__file__).parents[1] / "tools" / "paired_tests.py"), str(new)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    paired = subprocess.run([*tool, "--also", str(old), "a:b"], capture_output=True, text=True, env=env)
    assert paired.returncode == 0, paired.stderr
    assert "a vs b: collisions 30.0% vs 10.0%" in paired.stdout
    pooled = subprocess.run([*tool, "--also", str(old), "a:b", "a:rule", "--pooled"], capture_output=True,
                            text=True, env=env)  # fmt: skip
    # a's 12 crashes twice against b's 4 and the rule's 2: 24 of 80 against 6, each pair on its own seeds (one
    # seed's rows mixed across the pairs would pair a with the rule alone: 5%).
    pooled_line = (
        "pooled over 2 pairs, the firsts vs the seconds: collisions 30.0% vs 7.5% (worse, McNemar p<0.001)"
    )
    assert pooled_line in pooled.stdout, pooled.stdout
    refused = subprocess.run([*tool, "--also", str(other), "a:rule"], capture_output=True, text=True, env=env)
    assert refused.returncode == 2 and "rule drove other episodes" in refused.stderr
