"""The closed-loop evaluation (``evaluation.closed_loop``) and its Table 1 report (``evaluation.report``).

Unit tests on hand-made trial records check the table, the totals and the paper's rows; one short
run through the real processes (router, reference model server, one edge per trial on the simulated
phantom) checks that what the report says is what the per-trial records say.
"""

from __future__ import annotations

import json
import math
import random
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer

from evaluation.closed_loop import (
    ClosedLoopResult,
    SuccessJudge,
    TrajectoryPoint,
    TrialRecord,
    percentile,
    run_closed_loop,
    summarise,
)
from evaluation.paper import COLUMNS, NOT_COMPARABLE, PAPER_ROWS, PAPER_TEX, paper_row
from evaluation.report import (
    PAPER_MARK,
    format_table,
    our_row,
    parse_offline,
    table_rows,
    wilson_interval,
    write_report,
)
from protos import pb
from services.domain import Stage
from tests.waiting import group_pids, process_alive

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def _record(task: str, trial: int, success: bool, steps: int, latencies: list[float], **kw: object) -> TrialRecord:
    return TrialRecord(
        task=task,
        trial=trial,
        start_seed=1000 + trial,
        phantom_seed=0,
        success=success,
        steps=steps,
        end_reason="success" if success else "max_steps",
        latencies_ms=latencies,
        trajectory=[TrajectoryPoint(0, 0.3, 0.7, False), TrajectoryPoint(1, 0.45, 0.55, False)],
        startup_s=1.0,
        wall_s=3.0,
        **kw,  # type: ignore[arg-type]
    )


def _result(records: list[TrialRecord], trials: int = 3) -> ClosedLoopResult:
    return ClosedLoopResult(
        backend="reference",
        backend_args=[],
        tasks=["entry", "lumen", "calculus"],
        trials=trials,
        max_steps=50,
        seed=0,
        step_hz=4.0,
        deadline_s=0.15,
        vary_anatomy=False,
        records=records,
        wall_s=10.0,
    )


@pytest.fixture
def handmade() -> ClosedLoopResult:
    return _result(
        [
            _record("entry", 0, True, 12, [5.0, 6.0, 7.0]),
            _record("entry", 1, False, 50, [4.0, 40.0], fallbacks={"wall_contact_local": 2}, wall_contact_onsets=1),
            _record("entry", 2, True, 20, [5.5]),
            _record("lumen", 0, True, 5, [3.0, 3.0]),
            _record("lumen", 1, True, 7, [9.0]),
            _record("lumen", 2, True, 6, []),
            _record("calculus", 0, False, 50, [8.0], fallbacks={"deadline_miss": 1}),
            _record("calculus", 1, False, 50, [2.0]),
            _record("calculus", 2, False, 50, [1.0, 100.0]),
        ]
    )


# ------------------------------------------------------------------------------------ the table


def test_our_row_is_successes_over_trials(handmade: ClosedLoopResult) -> None:
    row = our_row(handmade)
    assert row.cells["entry"].sr_percent == pytest.approx(100 * 2 / 3)
    assert row.cells["lumen"].sr_percent == pytest.approx(100.0)
    assert row.cells["calculus"].sr_percent == pytest.approx(0.0)
    assert row.cells["total"].sr_percent == pytest.approx(100 * 5 / 9)
    # No offline figures given: mIoU and PR are unknown, never invented.
    assert all(row.cells[c].miou is None and row.cells[c].pr_percent is None for c in COLUMNS)


def test_table_text_has_dashes_without_offline_figures_and_marks_the_paper(handmade: ClosedLoopResult) -> None:
    text = format_table(table_rows(handmade), markdown=True)
    lines = text.splitlines()
    ours = lines[2]
    assert ours.startswith("| reference (classical baseline, not BiliVLA) |")
    cells = [c.strip() for c in ours.strip("|").split("|")]
    assert cells[1:] == ["-", "-", "66.67", "-", "-", "100.00", "-", "-", "0.00", "-", "-", "55.56"]
    paper_lines = [line for line in lines if PAPER_MARK in line and line.startswith("|")]
    assert len(paper_lines) == len(PAPER_ROWS)
    assert "| BiliVLA (Ours) † | 0.9162 | 90.82 | 72.73 |" in text
    assert NOT_COMPARABLE in text


def test_table_shows_offline_figures_given(handmade: ClosedLoopResult) -> None:
    offline = {"entry navigation": {"miou": 0.81234, "pr": 0.712}, "total": {"miou": 0.7, "pr": 0.6}}
    text = format_table(table_rows(handmade, offline), markdown=False)
    ours = text.splitlines()[3]
    assert ours.split("|")[1].split() == ["0.8123", "71.20", "66.67"]
    assert ours.split("|")[2].split() == ["-", "-", "100.00"]
    assert ours.split("|")[4].split() == ["0.7000", "60.00", "55.56"]


@pytest.mark.parametrize(
    ("offline", "message"),
    [
        ({"entry": {"miou": 0.9, "pr": 91.5}}, "fraction in"),  # PR in percent by mistake
        ({"entry": {"iou": 0.9}}, "unknown keys"),
        ({"entrance": {"miou": 0.9}}, "Did you mean"),
        ({"lumen": 0.9}, "must be a mapping"),
    ],
)
def test_bad_offline_figures_are_refused(offline: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_offline(offline)


def test_a_task_not_run_has_no_sr(handmade: ClosedLoopResult) -> None:
    only_entry = _result(handmade.task_records("entry"))
    only_entry.tasks = ["entry"]
    row = our_row(only_entry)
    assert row.cells["lumen"].sr_percent is None
    assert row.cells["total"].sr_percent == pytest.approx(100 * 2 / 3)


# ------------------------------------------------------------------------------- the numbers


def test_percentile_is_linear_interpolation() -> None:
    rng = random.Random(4)
    for n in (1, 2, 3, 10, 51):
        values = [rng.uniform(0, 100) for _ in range(n)]
        if n >= 2:
            cuts = statistics.quantiles(values, n=100, method="inclusive")
            assert percentile(values, 99) == pytest.approx(cuts[98])
            assert percentile(values, 50) == pytest.approx(statistics.median(values))
        assert percentile(values, 0) == min(values) and percentile(values, 100) == max(values)
    assert percentile([], 50) is None


def test_summary_aggregates_the_records(handmade: ClosedLoopResult) -> None:
    summary = summarise(handmade)
    entry = summary["entry"]
    assert (entry["trials"], entry["successes"]) == (3, 2)
    assert entry["mean_steps"] == pytest.approx((12 + 50 + 20) / 3)
    assert entry["mean_steps_success"] == pytest.approx(16.0)
    assert entry["fallbacks"] == {"wall_contact_local": 2}
    assert entry["latency_ms_p50"] == pytest.approx(statistics.median([5.0, 6.0, 7.0, 4.0, 40.0, 5.5]))
    assert summary["total"]["fallbacks"] == {"deadline_miss": 1, "wall_contact_local": 2}
    assert summary["total"]["decisions"] == 13
    assert summary["calculus"]["mean_steps_success"] is None


def test_wilson_interval() -> None:
    # No success in n trials: the upper bound has the closed form z² / (n + z²).
    z = 1.959964
    assert wilson_interval(0, 11)[0] == 0.0
    assert wilson_interval(0, 11)[1] == pytest.approx(z * z / (11 + z * z))
    low, high = wilson_interval(8, 11)
    assert low < 8 / 11 < high
    assert (1 - high, 1 - low) == pytest.approx(wilson_interval(3, 11))


def test_result_json_round_trip(handmade: ClosedLoopResult) -> None:
    data = json.loads(json.dumps(handmade.to_json(), allow_nan=False))
    again = ClosedLoopResult.from_json(data)
    assert again == handmade
    assert data["records"][1]["latency_ms_p99"] == pytest.approx(percentile([4.0, 40.0], 99))


def test_write_report_on_handmade_records(handmade: ClosedLoopResult, tmp_path: Path) -> None:
    files = write_report(handmade, tmp_path, {"calculus": {"miou": 0.5}})
    for png in (files.sr_png, files.trajectories_png, files.latency_png):
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5_000
    results = json.loads(files.results_json.read_text())
    assert results["summary"]["entry"]["successes"] == 2
    assert results["table"][0]["cells"]["calculus"] == {"miou": 0.5, "pr_percent": None, "sr_percent": 0.0}
    assert [r["from_paper"] for r in results["table"]] == [False] + [True] * len(PAPER_ROWS)
    report = files.report_md.read_text()
    assert "Not the paper's protocol" in report  # 3 trials, not 11
    assert "| entry | 1 | 1001 | failed | 50 | max_steps |" in report


# ---------------------------------------------------------------------------------- the judge


def _step(seq: int, action: pb.Action) -> pb.ExecutedDecision:
    return pb.ExecutedDecision(seq=seq, executed_action=action, decision=pb.Decision(), decision_latency_s=0.005)


def test_calculus_needs_the_stop_on_the_centred_frame_in_either_order() -> None:
    centred = pb.SimTruth(seq=3, calculus_centred=True)
    stop = _step(3, pb.ACTION_STOP)
    for executed, truths in (([stop], [centred]), ([], [centred])):
        judge = SuccessJudge(Stage.CALCULUS_LOCALISATION)
        succeeded = judge.feed(executed, truths)
        if not executed:  # the truth came first: no stop yet …
            assert not succeeded
            succeeded = judge.feed([stop], [centred])  # … until its step's stop arrives
        assert succeeded and judge.success_seq == 3


def test_a_stop_on_another_frame_does_not_count() -> None:
    judge = SuccessJudge(Stage.CALCULUS_LOCALISATION)
    truths = [pb.SimTruth(seq=3, calculus_centred=True), pb.SimTruth(seq=4, calculus_centred=False)]
    assert not judge.feed([_step(3, pb.ACTION_FORWARD), _step(4, pb.ACTION_STOP)], truths)
    assert len(judge.model_steps) == 2


def test_entry_and_lumen_need_no_action() -> None:
    assert SuccessJudge(Stage.ENTRY_NAVIGATION).feed([], [pb.SimTruth(seq=1, entry_reached=True)])
    assert SuccessJudge(Stage.LUMEN_TRAVERSAL).feed([], [pb.SimTruth(seq=1, calculus_discovered=True)])
    assert not SuccessJudge(Stage.LUMEN_TRAVERSAL).feed([], [pb.SimTruth(seq=1, entry_reached=True)])


# ------------------------------------------------------------------------------- the paper's rows


def test_paper_rows_are_on_the_tex_lines_they_cite() -> None:
    tex = Path(PAPER_TEX)
    if not tex.is_file():
        pytest.skip(f"{tex} is not on this machine")
    lines = tex.read_text().splitlines()
    for row in PAPER_ROWS:
        text = " ".join(lines[n - 1] for n in row.tex_lines).replace("51,69", "51.69")
        printed = [float(v) for v in re.findall(r"\d+\.\d+", text)]
        wanted = [v for c in COLUMNS for v in (row.cells[c].miou, row.cells[c].pr_percent, row.cells[c].sr_percent)]
        assert printed == wanted, row.model


def test_paper_srs_that_are_k_of_11_add_up() -> None:
    for row in PAPER_ROWS:
        tasks = [row.cells[c].sr_percent for c in COLUMNS[:3]]
        k_of_11 = all(min(abs(sr - 100 * k / 11) for k in range(12)) < 0.01 for sr in tasks)
        if k_of_11:
            assert statistics.fmean(tasks) == pytest.approx(row.cells["total"].sr_percent, abs=0.01), row.model
    # The two rows that are not k/11 (module docstring of evaluation.paper).
    assert not any(abs(paper_row("Qwen3-VL").cells["entry"].sr_percent - 100 * k / 11) < 0.01 for k in range(12))
    assert paper_row("BiliVLA (Ours)").cells["total"].sr_percent == pytest.approx(100 * 28 / 33, abs=0.01)


# ------------------------------------------------------------------- through the real processes


def _pids(out: Path) -> list[int]:
    return group_pids(out / "logs")


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_short_closed_loop_run_and_its_report(tmp_path: Path) -> None:
    max_steps = 8
    # What is tested is the bookkeeping, not the supervisor: a camera thread starved by a loaded CI
    # host must not latch a stale-camera fault here (the product default is 0.2 s).
    patient = {"camera.max_frame_age_s": 1.0}
    tasks = ["entry", "lumen", "calculus"]
    # The easy phantom: on the default one the reference may latch a wall-contact fault (seed 3's entry
    # did at load 14), a trial's legitimate end but not the bookkeeping this checks.
    result = run_closed_loop(
        "reference", [], tasks, 1, max_steps, 3, 5.0, tmp_path, edge_overrides=patient, difficulty="easy"
    )
    assert [(r.task, r.trial) for r in result.records] == [("entry", 0), ("lumen", 0), ("calculus", 0)]
    for r in result.records:
        assert not r.infrastructure, r.end_reason
        assert r.end_reason in ("success", "max_steps"), r.end_reason
        assert 1 <= r.steps <= max_steps
        assert r.success or r.steps == max_steps
        assert len(r.latencies_ms) <= r.steps
        assert r.truth_samples >= r.steps and r.trajectory
        assert 0 < r.startup_s < r.wall_s
    # Entry starts 20-30 mm before the papilla and a forward step is 2 mm (0.4 rad on a 5 mm roller):
    # no policy reaches it in 8 steps, so this trial must end on the budget.
    assert not result.task_records("entry")[0].success

    files = write_report(result, tmp_path)
    results = json.loads(files.results_json.read_text())
    records = results["closed_loop"]["records"]
    for task in ("entry", "lumen", "calculus", "total"):
        mine = [r for r in records if task in ("total", r["task"])]
        successes = sum(r["success"] for r in mine)
        row = next(r for r in results["table"] if not r["from_paper"])
        assert row["cells"][task]["sr_percent"] == pytest.approx(100 * successes / len(mine))
        assert results["summary"][task]["successes"] == successes
        latencies = [v for r in mine for v in r["latencies_ms"]]
        assert results["summary"][task]["latency_ms_p50"] == pytest.approx(statistics.median(latencies))
        cuts = statistics.quantiles(latencies, n=100, method="inclusive")
        assert results["summary"][task]["latency_ms_p99"] == pytest.approx(cuts[98])
    journal = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert [r["success"] for r in journal] == [r["success"] for r in records]

    report = files.report_md.read_text()
    assert "Not the paper's protocol" in report
    assert report.count(PAPER_MARK) >= len(PAPER_ROWS) and NOT_COMPARABLE in report
    for png in (files.sr_png, files.trajectories_png, files.latency_png):
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5_000
    # Router, server and the three edges have all exited.
    pids = _pids(tmp_path)
    assert len(pids) == 5 and not [p for p in pids if process_alive(p)]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_an_edge_that_cannot_start_is_an_infrastructure_failure(tmp_path: Path) -> None:
    result = run_closed_loop("reference", [], ["calculus"], 1, 5, 0, 5.0, tmp_path, edge_overrides={"camera.fsp": 30.0})
    (record,) = result.records
    assert not record.success and record.infrastructure
    assert "exited with 2" in record.end_reason
    assert math.isnan(record.startup_s)
    assert "unknown config key 'camera.fsp'" in (tmp_path / "logs" / "edge-calculus-00.log").read_text()
    assert result.sr() == 0.0
    assert not [p for p in _pids(tmp_path) if process_alive(p)]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ctrl_c_stops_every_process_of_the_run(tmp_path: Path) -> None:
    code = "import typer; from evaluation.report import eval_command; typer.run(eval_command)"
    run = subprocess.Popen(
        [sys.executable, "-c", code, "--trials", "3", "--tasks", "entry", "--out", str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    pids_file = tmp_path / "logs" / "pids"
    end = time.monotonic() + 60
    while time.monotonic() < end and not (pids_file.exists() and "edge-entry-00" in pids_file.read_text()):
        time.sleep(0.1)
    time.sleep(1.5)  # into the trial
    pids = _pids(tmp_path)
    assert len(pids) == 3 and all(process_alive(p) for p in pids), pids
    interrupted = time.monotonic()
    run.send_signal(signal.SIGINT)
    try:
        run.wait(timeout=30)
    except subprocess.TimeoutExpired:
        # Once in CI (stop 22, load about 2) the run had not ended 30 s after Ctrl-C; cause unknown, and
        # its logs were gone by the time they were looked for: the failure now carries them.
        run.kill()
        output = run.communicate()[0].decode(errors="replace")
        logs = {f.name: f.read_text(errors="replace").splitlines()[-8:] for f in (tmp_path / "logs").glob("*.log")}
        alive = [p for p in pids if process_alive(p)]
        pytest.fail(f"not ended 30 s after Ctrl-C; alive {alive}; output:\n{output[-3000:]}\nlogs: {logs}")
    print(f"the run ended {time.monotonic() - interrupted:.1f} s after Ctrl-C")
    end = time.monotonic() + 15
    while [p for p in pids if process_alive(p)] and time.monotonic() < end:
        time.sleep(0.1)
    assert not [p for p in pids if process_alive(p)], "a process of the evaluation survived Ctrl-C"
    assert not (tmp_path / "report.md").exists()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_stale_camera_fault_ends_the_trial_and_is_flagged(tmp_path: Path) -> None:
    # Every frame is older than 0.1 ms: the supervisor latches a camera-stale fault at the first step.
    stale = {"camera.max_frame_age_s": 0.0001}
    result = run_closed_loop("reference", [], ["lumen"], 1, 5, 0, 5.0, tmp_path, edge_overrides=stale, infra_retries=1)
    (record,) = result.records
    assert not record.success and record.infrastructure
    # Redone once from the same start pose, and lost again: the record says so, SR stays 0/1.
    assert len(record.voided) == 1 and record.voided[0].startswith("fault: camera stale")
    assert (tmp_path / "logs" / "edge-lumen-00-retry1.log").is_file()
    assert record.end_reason.startswith("fault: camera stale")
    assert record.fallbacks == {"camera_stale": 1} and record.steps == 0
    assert result.sr("lumen") == 0.0


def test_edge_set_values_are_read_as_toml() -> None:
    from evaluation.report import _edge_overrides

    assert _edge_overrides(["camera.max_frame_age_s=1", "cart_id=cart-9", "wall_detector.enabled=false"]) == {
        "camera.max_frame_age_s": 1,
        "cart_id": "cart-9",
        "wall_detector.enabled": False,
    }
    with pytest.raises(typer.BadParameter, match="key=value"):
        _edge_overrides(["camera.fps"])


@pytest.mark.timeout(240)
def test_bilivla_eval_scores_a_dataset_and_runs_the_loop(tmp_path: Path) -> None:
    """`bilivla data generate` then `bilivla eval --dataset`: the Table 1 row has offline mIoU / PR for
    every task and the closed-loop SR of the task that ran."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"}

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "apps.cli", *args],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=200,
            env=env,
        )

    made = cli("data", "generate", str(tmp_path / "ds"), "--size", "0.01", "--seed", "1")
    assert made.returncode == 0, made.stderr
    ran = cli(
        "eval", "--tasks", "lumen", "--trials", "1", "--max-steps", "6", "--dataset", str(tmp_path / "ds"),
        "--limit", "12", "--no-baselines", "--out", str(tmp_path / "out"),
    )  # fmt: skip
    assert ran.returncode == 0, ran.stdout + ran.stderr
    ours = next(line for line in ran.stdout.splitlines() if line.startswith("reference"))
    cells = [c.split() for c in ours.split("|")[1:]]
    assert all(len(c) == 3 for c in cells), ours
    for task_cells in cells:
        miou, pr = float(task_cells[0]), float(task_cells[1])
        assert 0.0 < miou <= 1.0 and 0.0 <= pr <= 100.0
    assert cells[1][2] != "-" and cells[0][2] == "-"  # SR only for the task that ran
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert len(results["closed_loop"]["records"]) == 1
    assert set(results["offline"]) == {"entry", "lumen", "calculus", "total"}
    # The report says which dataset and how many test frames stand behind mIoU / PR, and the rate.
    source = results["offline_source"]
    assert source["dataset"] == str(tmp_path / "ds") and source["split"] == "test"
    from evaluation.dataset import load_records

    scored = len(load_records(tmp_path / "ds", "test")[:12])  # --limit 12 of a 10 % test split of 100 frames
    assert source["frames"]["total"] == scored == sum(source["frames"][t] for t in ("entry", "lumen", "calculus"))
    assert results["protocol"]["step_hz"] == 2.0 and results["protocol"]["difficulty"] == "default"
    report = (tmp_path / "out" / "report.md").read_text()
    assert f"`{tmp_path / 'ds'}` (test split)" in report and "not the paper's 2 Hz" not in report


# ------------------------------------------------------------------- baselines, provenance, fixes


def test_report_shows_baselines_the_data_behind_each_row_and_a_rate_other_than_2_hz(
    handmade: ClosedLoopResult, tmp_path: Path
) -> None:
    from evaluation.report import ORACLE_NOTE, Evaluated

    oracle = Evaluated(_result(handmade.records), "oracle (upper bound)", {}, {"note": ORACLE_NOTE}, baseline=True)
    source = {
        "dataset": "/data/ds",
        "split": "test",
        "frames": {"entry": 30, "lumen": 26, "calculus": 44, "total": 100},
    }
    files = write_report(handmade, tmp_path, {"total": {"miou": 0.5, "pr": 0.4}}, source=source, others=[oracle])
    report = files.report_md.read_text()
    assert "**Step rate 4 Hz, not the paper's 2 Hz.**" in report  # the handmade run's 4 Hz is flagged
    assert (
        "| reference (classical baseline, not BiliVLA) | `/data/ds` (test split) | 30 / 26 / 44 / 100 | 4 Hz" in report
    )
    assert f"| oracle (upper bound) | {ORACLE_NOTE} | - |" in report
    results = json.loads(files.results_json.read_text())
    assert [r["label"] for r in results["rows"]] == [
        "reference (classical baseline, not BiliVLA)",
        "oracle (upper bound)",
    ]
    assert [r["from_paper"] for r in results["table"]] == [False, False] + [True] * len(PAPER_ROWS)
    assert results["rows"][1]["baseline"] and results["rows"][1]["summary"]["total"]["trials"] == 9


def test_rows_of_earlier_runs_stand_beside_only_on_the_same_protocol(
    handmade: ClosedLoopResult, tmp_path: Path
) -> None:
    from evaluation.report import load_beside, protocol

    write_report(handmade, tmp_path / "earlier")
    rows = load_beside([tmp_path / "earlier" / "results.json"], protocol(handmade))
    assert [r.result for r in rows] == [handmade]
    other = protocol(handmade) | {"seed": 1}
    with pytest.raises(ValueError, match="another protocol"):
        load_beside([tmp_path / "earlier" / "results.json"], other)


@pytest.mark.timeout(300)
def test_dataset_scoring_follows_a_registry_version(tmp_path: Path) -> None:
    """`--serve-arg=--registry R --serve-arg=--version V` with --dataset scores what the server serves
    (it used to fail with 'missing model_dir')."""
    from evaluation.dataset import DatasetConfig, generate
    from evaluation.report import _offline_figures, _served_version
    from model_server.registry import pack

    assert _served_version(["--registry", "/r", "--version=ref/1"]) == ("/r", "ref/1")
    assert _served_version(["--set", "registry=/r", "--set=version=a/b"]) == ("/r", "a/b")
    assert _served_version(["--model", "m"]) == (None, None)
    generate(tmp_path / "ds", size=0.003, seed=2, config=DatasetConfig(difficulty="easy"))
    pack(None, tmp_path / "registry", "ref", "1", backend="reference")
    served = ["--registry", str(tmp_path / "registry"), "--version", "ref/1"]  # the --serve-arg values
    figures, source = _offline_figures("qwen-vl", None, None, tmp_path / "ds", 6, served)
    from evaluation.dataset import load_records

    assert set(figures) >= {"total"} and source["dataset"] == str(tmp_path / "ds")
    assert source["frames"]["total"] == len(load_records(tmp_path / "ds", "test")[:6])
    with pytest.raises(typer.Exit):
        _offline_figures("qwen-vl", None, None, tmp_path / "ds", 6, ["--version", "ref/1"])  # no registry


def test_a_router_port_in_use_is_refused_not_shared() -> None:
    import socket

    from services.processes import port_or_free

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match=f"port {port} is in use"):
            port_or_free(port, "router")
    assert port_or_free(0, "router") > 0


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_baselines_run_beside_the_evaluated_backend(tmp_path: Path) -> None:
    """`bilivla eval` runs the oracle and always-forward on the same seeds, each through its own
    server, on a router port given to it; the report holds their rows."""
    from evaluation.report import run_eval
    from services.processes import free_port

    patient = {"camera.max_frame_age_s": 1.0}
    result, files, others = run_eval(
        "reference", [], ["lumen"], 1, 4, 11, 2.0, tmp_path, baselines=("oracle", "always-forward", "majority"),
        edge_overrides=patient, router_port=free_port(),
    )  # fmt: skip
    assert [e.result.backend for e in others] == ["oracle", "always-forward"], "majority needs a dataset"
    for e in [*others]:
        (record,) = e.result.records
        assert record.start_seed == result.records[0].start_seed, "the same start pose"
        assert not record.infrastructure, record.end_reason
    oracle = others[0].result.records[0]
    assert oracle.steps >= 1 and oracle.fallbacks.get("format_failure", 0) < oracle.steps, "it found the truth"
    forward = others[1].result.records[0]
    assert set(forward.actions) <= {"forward", "backward"}, forward.actions
    results = json.loads(files.results_json.read_text())
    assert [r["backend"] for r in results["rows"]] == ["reference", "oracle", "always-forward"]
