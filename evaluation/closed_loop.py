"""Closed-loop success rate like the paper's Sec. V protocol, through the deployed stack.

``run_closed_loop(backend, backend_args, tasks, trials=11, max_steps=50, seed=0, …)`` starts a Zenoh
router and one model server (``bilivla serve --backend BACKEND *backend_args``) as processes on
loopback, then runs every trial of every task as an operator would: it never calls the policy.

One trial = one fresh edge process on the simulated phantom, started as any run is: ``bilivla edge
--sim --sim-start TASK --sim-seed PHANTOM --sim-start-seed START`` (edge agent, safety supervisor,
CANopen master, simulated CiA 402 drives), whose drives' zero sits at ``Phantom.start_joints(task,
rng)`` for the trial's task, and whose steps are flight-recorded under ``<out>/recordings``. A fresh
process per trial is the simulated counterpart of re-placing the scope and homing the drives; it
costs about a second (measured: edge spawn → liveliness token, ``TrialRecord.startup_s``).

Seeds: with ``vary_anatomy`` (the default) each trial draws its own phantom,
``Phantom(start_seed, difficulty)``: a new anatomy, scope and conditions per trial; without it every
trial runs on ``Phantom(seed, difficulty)``, as the paper uses one physical phantom. The start pose
of trial ``i`` of task ``t`` is drawn from ``start_seed = SeedSequence([seed, t, i])``: start poses
are reproducible and independent of which tasks or how many trials are run. ``difficulty`` is a
preset of sim.difficulty (``default``, the evaluation's; ``easy``, the demo's; ``hard``). Runs are not
bit for bit: which noisy camera frame a step sees, the phantom's clock (its motion) and the host's
load (deadline misses) depend on timing.

The operator's side, per trial: wait for the cart's liveliness and for it to see the server, send
the task's StageCommand, ENABLE, then judge on the simulator's ground truth (``bilivla/sim/<cart>/
truth``, never seen by the edge or the server) with ``sim.success.stage_succeeded``: the paper's
criteria (entry reached; calculus discovered; calculus centred and close, and the model's ``stop``
executed). The trial ends on the first of:

* success: a ground-truth sample of the trial meets the criterion; for calculus localisation, the
  sample of the very step whose ``stop`` was executed (sample and ExecutedDecision pair by ``seq``);
* ``max_steps`` model steps executed: the cart is paused, and the ground truth published with the
  pause (the view after the last step's motion) is judged too;
* a latched fault or an emergency stop of the supervisor (failure, the fault text as reason; a
  stale camera or a drive fault is flagged ``infrastructure``: on the simulated cart it comes from
  the host, e.g. a camera thread starved of CPU, not from the policy);
* no executed step for ``stall_timeout_s``, the edge process exiting, or ``trial_timeout_s`` in all
  (failure, ``end_reason`` says which).

Steps: the simulator publishes a ground-truth sample for each command, of the frame that step was
decided on (``frame_id``); a success is seen on the frame after the motion that achieved it, and ``steps`` counts
that step too (as ``apps.demo`` does). The steps after it, before the pause lands, are not counted.

A trial whose edge does not come up is a failure too (``infrastructure=True``, so the report can say
that the number is not the policy's): SR is always successes / trials.

Ctrl-C (``KeyboardInterrupt``) or any exception stops every process started here (SIGINT, then
SIGKILL: ``services.processes.ProcessGroup``); finished trials are in ``<out>/trials.jsonl`` as they
end. Raises ``RuntimeError`` when the router or the model server does not come up (the message names
the log to read) and ``ValueError`` for bad arguments.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import statistics
import subprocess
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.domain import Stage
from services.stats import percentile
from services.wire import is_model_step

if TYPE_CHECKING:
    import zenoh

    from services.operator import CartLink
    from services.processes import ProcessGroup

log = logging.getLogger("bilivla.eval")

DEFAULT_TASKS: tuple[Stage, ...] = (Stage.ENTRY_NAVIGATION, Stage.LUMEN_TRAVERSAL, Stage.CALCULUS_LOCALISATION)


@dataclass(frozen=True, slots=True)
class TrajectoryPoint:
    """One ground-truth sample: the task target's box centre (normalised; None when not visible)."""

    seq: int
    x: float | None
    y: float | None
    wall_contact: bool


@dataclass(slots=True)
class TrialRecord:
    task: str  # Stage value: entry, lumen or calculus
    trial: int
    start_seed: int  # the start pose's seed
    phantom_seed: int
    success: bool
    steps: int  # model steps executed (requests answered or failed after taking time), ≤ max_steps
    end_reason: str  # success, max_steps, fault: …, estop, stalled: …, edge exited …, timeout …, start: …
    infrastructure: bool = False  # the trial failed for a reason outside the policy (edge did not start …)
    fallbacks: dict[str, int] = field(default_factory=dict)  # supervisor fallback reason → commands
    actions: dict[str, int] = field(default_factory=dict)  # executed action → commands
    wall_contact_samples: int = 0  # ground-truth samples in wall contact
    wall_contact_onsets: int = 0  # times the tip went into wall contact (no contact → contact)
    truth_samples: int = 0
    latencies_ms: list[float] = field(default_factory=list)  # decision latency of every decided step
    trajectory: list[TrajectoryPoint] = field(default_factory=list)
    startup_s: float = math.nan  # edge process spawn → its liveliness token
    wall_s: float = 0.0  # the whole trial, spawn to stopped
    voided: list[str] = field(default_factory=list)  # end reasons of attempts redone (infrastructure)

    @property
    def latency_ms_p50(self) -> float | None:
        return percentile(self.latencies_ms, 50)

    @property
    def latency_ms_p99(self) -> float | None:
        return percentile(self.latencies_ms, 99)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["trajectory"] = [[p.seq, p.x, p.y, p.wall_contact] for p in self.trajectory]
        data["latency_ms_p50"] = self.latency_ms_p50
        data["latency_ms_p99"] = self.latency_ms_p99
        if math.isnan(self.startup_s):
            data["startup_s"] = None
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrialRecord:
        fields = {k: v for k, v in data.items() if k not in ("latency_ms_p50", "latency_ms_p99")}
        fields["trajectory"] = [TrajectoryPoint(int(s), x, y, bool(w)) for s, x, y, w in data.get("trajectory", [])]
        if fields.get("startup_s") is None:
            fields["startup_s"] = math.nan
        return cls(**fields)


@dataclass(slots=True)
class ClosedLoopResult:
    backend: str
    backend_args: list[str]
    tasks: list[str]
    trials: int
    max_steps: int
    seed: int
    step_hz: float
    deadline_s: float
    vary_anatomy: bool
    records: list[TrialRecord]
    wall_s: float = 0.0
    stack_startup_s: float = 0.0  # router + model server until the server's liveliness token
    difficulty: str = "default"
    edge_overrides: dict[str, Any] = field(default_factory=dict)  # EdgeConfig keys set for every trial

    def task_records(self, task: str | Stage) -> list[TrialRecord]:
        value = Stage.parse(task).value if isinstance(task, str) else task.value
        return [r for r in self.records if r.task == value]

    def successes(self, task: str | Stage | None = None) -> int:
        records = self.records if task is None else self.task_records(task)
        return sum(1 for r in records if r.success)

    def sr(self, task: str | Stage | None = None) -> float | None:
        """Success rate in [0, 1]: successes / trials run (None when no trial of it ran)."""
        records = self.records if task is None else self.task_records(task)
        return self.successes(task) / len(records) if records else None

    def latencies_ms(self, task: str | Stage | None = None) -> list[float]:
        records = self.records if task is None else self.task_records(task)
        return [v for r in records for v in r.latencies_ms]

    def fallbacks(self, task: str | Stage | None = None) -> dict[str, int]:
        records = self.records if task is None else self.task_records(task)
        total: Counter[str] = Counter()
        for r in records:
            total.update(r.fallbacks)
        return dict(sorted(total.items()))

    def to_json(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "records"}
        data["records"] = [r.to_json() for r in self.records]
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ClosedLoopResult:
        fields = dict(data)
        fields["records"] = [TrialRecord.from_json(r) for r in data["records"]]
        return cls(**fields)


def trial_start_seed(seed: int, task: Stage, trial: int) -> int:
    """The start pose seed of ``trial`` of ``task`` in a run seeded ``seed`` (module docstring)."""
    import numpy as np

    index = DEFAULT_TASKS.index(task)
    return int(np.random.SeedSequence([seed, index, trial]).generate_state(1)[0])


# ------------------------------------------------------------------------------------------- the run


def run_closed_loop(
    backend: str,
    backend_args: Sequence[str] = (),
    tasks: Iterable[str | Stage] = DEFAULT_TASKS,
    trials: int = 11,
    max_steps: int = 50,
    seed: int = 0,
    step_hz: float = 2.0,
    out: Path = Path("artifacts/eval"),
    *,
    deadline_s: float | None = None,
    vary_anatomy: bool = True,
    difficulty: str = "default",
    router_port: int = 0,
    edge_overrides: Mapping[str, Any] | None = None,
    server_timeout_s: float = 120.0,
    start_timeout_s: float = 60.0,
    stall_timeout_s: float | None = None,
    trial_timeout_s: float | None = None,
    infra_retries: int = 0,
    progress: bool = False,
) -> ClosedLoopResult:
    """Run ``trials`` trials of each task through router, model server and edge processes.

    ``deadline_s``: the edge's decision deadline (default ``min(0.25, 0.6 / step_hz)``, the demo's).
    ``router_port``: the router's port on 127.0.0.1 (0: a free one), so that runs can sit side by side.
    ``edge_overrides``: extra dotted ``EdgeConfig`` keys for every trial's edge (fault injection).
    ``stall_timeout_s`` / ``trial_timeout_s`` default to ``10 + 5 / step_hz`` and
    ``start_timeout_s + 30 + 3 · max_steps / step_hz``. ``infra_retries``: how often a trial that
    failed for infrastructure reasons is redone from the same start pose (its record lists the voided
    attempts; default 0: never). Writes logs and ``trials.jsonl`` under ``out``.
    """
    stages = [t if isinstance(t, Stage) else Stage.parse(t) for t in tasks]
    if not stages:
        raise ValueError("no tasks to evaluate: give entry, lumen and/or calculus")
    if trials < 1 or max_steps < 1 or step_hz <= 0:
        raise ValueError(f"trials ({trials}), max_steps ({max_steps}) and step_hz ({step_hz}) must be positive")
    from sim.difficulty import preset

    difficulty = preset(difficulty).name  # an unknown preset is refused here, before any process starts
    deadline = deadline_s if deadline_s is not None else min(0.25, 0.6 / step_hz)
    plan = _TrialPlan(
        max_steps=max_steps,
        step_hz=step_hz,
        deadline_s=deadline,
        start_timeout_s=start_timeout_s,
        stall_timeout_s=stall_timeout_s if stall_timeout_s is not None else 10.0 + 5.0 / step_hz,
        trial_timeout_s=(
            trial_timeout_s if trial_timeout_s is not None else start_timeout_s + 30.0 + 3.0 * max_steps / step_hz
        ),
        edge_overrides=dict(edge_overrides or {}),
        difficulty=difficulty,
    )
    result = ClosedLoopResult(
        backend=backend,
        backend_args=list(backend_args),
        tasks=[s.value for s in stages],
        trials=trials,
        max_steps=max_steps,
        seed=seed,
        step_hz=step_hz,
        deadline_s=deadline,
        vary_anatomy=vary_anatomy,
        records=[],
        difficulty=difficulty,
        edge_overrides=dict(edge_overrides or {}),
    )
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "trials.jsonl"
    journal.write_text("")
    began = time.monotonic()
    from services.config import ZenohConfig
    from services.processes import ProcessGroup, port_or_free, wait_port
    from services.signing import throwaway_keys
    from services.zenoh_session import open_session

    with ProcessGroup(out / "logs") as procs:
        router_port = port_or_free(router_port, "router")
        endpoint = f"tcp/127.0.0.1:{router_port}"
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_port(router_port, 15.0, router)
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        try:
            server_id = f"eval-server-{uuid.uuid4().hex[:6]}"
            # The product path with throwaway keys: the server signs every decision, each edge verifies.
            server_keys = throwaway_keys(out / "keys", [server_id])
            plan.edge_overrides["trust.server_keys_file"] = str(server_keys)
            signing_key = f"signing_key={out / 'keys' / f'server-{server_id}-decision-key.pem'}"
            serve = ["serve", "--connect", endpoint, "--server-id", server_id, "--backend", backend]
            serve += ["--set", signing_key, *backend_args]
            server = procs.start("server", serve)
            _wait_server(session, server_id, server, server_timeout_s, out / "logs" / "server.log")
            result.stack_startup_s = time.monotonic() - began
            for stage in stages:
                for trial in range(trials):
                    start_seed = trial_start_seed(seed, stage, trial)
                    spec = _TrialSpec(stage, trial, start_seed, start_seed if vary_anatomy else seed)
                    record = _run_trial(session, procs, endpoint, spec, plan, out / "logs")
                    voided: list[str] = []
                    while record.infrastructure and len(voided) < infra_retries:
                        # Redone from the same start pose, as a lab redoes a trial lost to its equipment.
                        voided.append(record.end_reason)
                        record = _run_trial(session, procs, endpoint, spec, plan, out / "logs", len(voided))
                    record.voided = voided
                    result.records.append(record)
                    with journal.open("a") as f:
                        f.write(json.dumps(record.to_json()) + "\n")
                    if progress:
                        print(_progress_line(record), flush=True)
                    if server.poll() is not None:
                        raise RuntimeError(
                            f"the model server exited with {server.returncode} during the run: "
                            f"see {out / 'logs' / 'server.log'}"
                        )
        finally:
            session.close()
    result.wall_s = time.monotonic() - began
    return result


def _progress_line(r: TrialRecord) -> str:
    p50 = "-" if r.latency_ms_p50 is None else f"{r.latency_ms_p50:.1f}"
    fallbacks = ", ".join(f"{k} {v}" for k, v in sorted(r.fallbacks.items())) or "none"
    return (
        f"{r.task:<9} trial {r.trial:>2}: {'success' if r.success else 'failed ':<7} {r.steps:>3} steps, "
        f"{r.end_reason}; p50 {p50} ms; fallbacks {fallbacks}; {r.wall_s:.1f} s"
    )


def _wait_server(
    session: zenoh.Session, server_id: str, process: subprocess.Popen[bytes], timeout_s: float, log: Path
) -> None:
    from services import keys

    seen = threading.Event()
    token = session.liveliness().declare_subscriber(keys.alive_server(server_id), lambda _s: seen.set(), history=True)
    try:
        end = time.monotonic() + timeout_s
        while not seen.wait(0.1):
            if process.poll() is not None:
                raise RuntimeError(f"the model server exited with {process.returncode} at start: see {log}")
            if time.monotonic() > end:
                raise RuntimeError(f"the model server did not come up in {timeout_s:.0f} s: see {log}")
    finally:
        token.undeclare()


# ------------------------------------------------------------------------------------------ one trial


@dataclass(frozen=True, slots=True)
class _TrialSpec:
    stage: Stage
    trial: int
    start_seed: int
    phantom_seed: int


@dataclass(frozen=True, slots=True)
class _TrialPlan:
    max_steps: int
    step_hz: float
    deadline_s: float
    start_timeout_s: float
    stall_timeout_s: float
    trial_timeout_s: float
    edge_overrides: dict[str, Any]
    difficulty: str = "default"


class _TrialWatcher:
    """ExecutedDecisions and ground truth of one cart, in arrival order."""

    def __init__(self, session: zenoh.Session, cart_id: str) -> None:
        from services import keys

        self.changed = threading.Condition()
        self.executed: list[Any] = []
        self.truths: list[Any] = []
        self._subs = [
            session.declare_subscriber(keys.executed(cart_id), self._on_executed),
            session.declare_subscriber(keys.sim_truth(cart_id), self._on_truth),
        ]

    def _on_executed(self, sample: Any) -> None:
        from protos import pb

        message = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        with self.changed:
            self.executed.append(message)
            self.changed.notify_all()

    def _on_truth(self, sample: Any) -> None:
        from protos import pb

        message = pb.SimTruth.FromString(sample.payload.to_bytes())
        with self.changed:
            self.truths.append(message)
            self.changed.notify_all()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _run_trial(
    session: zenoh.Session,
    procs: ProcessGroup,
    endpoint: str,
    spec: _TrialSpec,
    plan: _TrialPlan,
    logs: Path,
    attempt: int = 0,
) -> TrialRecord:
    from services.operator import CartLink

    name = f"edge-{spec.stage.value}-{spec.trial:02d}" + (f"-retry{attempt}" if attempt else "")
    cart_id = f"eval-{spec.stage.value}-{spec.trial:02d}-{uuid.uuid4().hex[:6]}"
    watcher = _TrialWatcher(session, cart_id)
    link = CartLink(session, cart_id, operator_id="eval")
    began = time.monotonic()
    try:
        overrides = {
            "step_hz": plan.step_hz,
            "decision_deadline_s": plan.deadline_s,
            # Every trial is flight-recorded like any run, beside the evaluation's logs.
            "recorder.directory": str(logs.parent / "recordings"),
            # As apps.demo.SIM_CAN_ARGS: margins for a loaded host (the simulator is the edge's child process).
            "can.heartbeat_period_s": 0.1,
            "can.sdo_timeout_s": 1.0,
            **plan.edge_overrides,
        }
        args = [
            "edge",
            "--sim",
            "--sim-start",
            spec.stage.value,
            "--sim-seed",
            str(spec.phantom_seed),
            "--sim-start-seed",
            str(spec.start_seed),
            "--sim-difficulty",
            plan.difficulty,
            "--cart-id",
            cart_id,
            "--connect",
            endpoint,
            "--metrics-port",
            "0",
            *(arg for key, value in overrides.items() for arg in ("--set", f"{key}={_toml_value(value)}")),
        ]
        process = procs.start(name, args)
        outcome = _operate(link, watcher, process, spec, plan, logs / f"{name}.log")
    finally:
        procs.stop(name)
        watcher.close()
        link.close()
    with watcher.changed:
        executed = list(watcher.executed)
        truths = list(watcher.truths)
    return _record(spec, outcome, executed, truths, time.monotonic() - began)


@dataclass(frozen=True, slots=True)
class _Outcome:
    success: bool
    end_reason: str
    infrastructure: bool = False
    startup_s: float = math.nan
    last_seq: int | None = None  # the trial's last model step (None: every step the watcher saw)


class SuccessJudge:
    """The paper's criterion (``sim.success.stage_succeeded``) on the ground truth, as it arrives.

    A ground-truth sample and the ExecutedDecision of the same edge step carry the same ``seq``; the
    simulator publishes the truth (of the step's frame) when it sees the command. Calculus localisation
    needs the model's ``stop``: it is taken from the model step with the sample's ``seq``, so a stop
    counts only on a frame where the calculus was centred and close, whichever of the two messages
    arrives first.
    """

    def __init__(self, stage: Stage) -> None:
        self.stage = stage
        self.model_steps: list[Any] = []  # ExecutedDecisions of model steps, in order
        self._actions: dict[int, int] = {}  # seq → executed action of the model step
        self._truths: dict[int, list[Any]] = {}
        self._seen_executed = self._seen_truths = 0
        self.success_seq: int | None = None

    def feed(self, executed: Sequence[Any], truths: Sequence[Any]) -> bool:
        """Look at what arrived since the last call (both lists only grow); True once succeeded."""
        from protos import pb
        from sim.success import stage_succeeded

        for e in executed[self._seen_executed :]:
            if is_model_step(e):
                self.model_steps.append(e)
                self._actions[e.seq] = e.executed_action
                for t in self._truths.get(e.seq, []):
                    self._check(stage_succeeded(self.stage, t, e.executed_action), e.seq)
        self._seen_executed = len(executed)
        for t in truths[self._seen_truths :]:
            self._truths.setdefault(t.seq, []).append(t)
            action = self._actions.get(t.seq, pb.ACTION_UNSPECIFIED)
            self._check(stage_succeeded(self.stage, t, action), t.seq)
        self._seen_truths = len(truths)
        return self.success_seq is not None

    def _check(self, met: bool, seq: int) -> None:
        if met and self.success_seq is None:
            self.success_seq = seq


def _operate(
    link: CartLink,
    watcher: _TrialWatcher,
    process: subprocess.Popen[bytes],
    spec: _TrialSpec,
    plan: _TrialPlan,
    log: Path,
) -> _Outcome:
    """The operator's side of one trial (module docstring); returns how it ended."""
    from protos import pb
    from services.domain import ControlCommand, Mode
    from services.wire import PB_TO_MODE, STAGE_TO_PB

    began = time.monotonic()
    end = began + plan.trial_timeout_s
    while not link.wait_alive(0.25) and process.poll() is None and time.monotonic() - began < plan.start_timeout_s:
        pass
    if not link.alive:
        exited = process.poll()
        detail = f"it exited with {exited}" if exited is not None else f"not alive after {plan.start_timeout_s:.0f} s"
        return _Outcome(False, f"start: the edge did not come up ({detail}); see {log}", infrastructure=True)
    startup_s = time.monotonic() - began
    if link.wait_for(lambda s: s.server_alive, 30.0) is None:
        return _Outcome(False, "start: the edge does not see the model server", True, startup_s)
    wanted = STAGE_TO_PB[spec.stage]
    link.send_stage(spec.stage)
    if link.wait_for(lambda s: s.stage == wanted, 10.0) is None:
        return _Outcome(False, f"start: the edge did not confirm stage {spec.stage.label}", True, startup_s)
    link.send_control(ControlCommand.ENABLE, f"eval {spec.stage.value} trial {spec.trial}")
    if link.wait_for(lambda s: PB_TO_MODE.get(s.mode, Mode.IDLE).moves, 10.0) is None:
        state = link.state
        why = state.fault if state is not None and state.fault else "no autonomous mode within 10 s"
        return _Outcome(False, f"start: enable refused ({why})", True, startup_s)

    judge = SuccessJudge(spec.stage)
    last_progress = time.monotonic()
    seen_executed = 0
    while True:
        with watcher.changed:
            if judge.feed(watcher.executed, watcher.truths):
                outcome = _Outcome(True, "success", startup_s=startup_s, last_seq=judge.success_seq)
                break
            if len(watcher.executed) != seen_executed:
                seen_executed, last_progress = len(watcher.executed), time.monotonic()
            state = link.state
            if state is not None and state.mode == pb.MODE_FAULT:
                # A stale camera or a drive fault is the simulator's host (a starved camera thread, a
                # late heartbeat) in this setting, not the policy: flagged, still a failure.
                host = state.last_fallback in (pb.FALLBACK_CAMERA_STALE, pb.FALLBACK_DRIVE_FAULT)
                outcome = _Outcome(False, f"fault: {state.fault or 'latched'}", host, startup_s)
                break
            if state is not None and state.mode == pb.MODE_ESTOP:
                outcome = _Outcome(False, "estop", startup_s=startup_s)
                break
            if len(judge.model_steps) >= plan.max_steps:
                last = judge.model_steps[plan.max_steps - 1].seq
                outcome = _Outcome(False, "max_steps", startup_s=startup_s, last_seq=last)
                break
            now = time.monotonic()
            if process.poll() is not None:
                outcome = _Outcome(False, f"edge exited with {process.returncode}; see {log}", True, startup_s)
                break
            if now - last_progress > plan.stall_timeout_s:
                outcome = _Outcome(False, f"stalled: no step for {plan.stall_timeout_s:.0f} s", startup_s=startup_s)
                break
            if now > end:
                outcome = _Outcome(False, f"timeout after {plan.trial_timeout_s:.0f} s", startup_s=startup_s)
                break
            watcher.changed.wait(0.1)

    if process.poll() is None and outcome.end_reason in ("success", "max_steps"):
        with watcher.changed:
            before = len(watcher.truths)
        link.send_control(ControlCommand.PAUSE, "eval: trial over")
        paused = link.wait_for(lambda s: s.mode == pb.MODE_PAUSED, 5.0) is not None
        if paused and outcome.end_reason == "max_steps":
            # The pause publishes the ground truth after the last step's motion: judge it too, unless a
            # model step beyond the budget slipped in before the pause reached the edge.
            with watcher.changed:
                watcher.changed.wait_for(lambda: len(watcher.truths) > before, 2.0)
                last = outcome.last_seq
                beyond = any(is_model_step(e) and last is not None and e.seq > last for e in watcher.executed)
                if not beyond and judge.feed(watcher.executed, watcher.truths):
                    outcome = _Outcome(True, "success", startup_s=startup_s, last_seq=last)
    return outcome


def _record(spec: _TrialSpec, outcome: _Outcome, executed: list[Any], truths: list[Any], wall_s: float) -> TrialRecord:
    """The trial's record from what the cart published (ExecutedDecisions, ground truth)."""
    from services.wire import PB_TO_ACTION, PB_TO_REASON, TARGET_TO_PB

    if outcome.last_seq is not None:
        # What the edge did after the trial ended (before the pause reached it) is not the trial's.
        executed = [e for e in executed if e.seq <= outcome.last_seq]
    model_steps = [e for e in executed if is_model_step(e)]
    fallbacks = Counter(PB_TO_REASON[e.reason].value for e in executed if e.reason in PB_TO_REASON)
    actions = Counter(PB_TO_ACTION[e.executed_action].value for e in executed if e.executed_action in PB_TO_ACTION)
    latencies = [e.decision_latency_s * 1000.0 for e in model_steps if e.HasField("decision")]
    target = TARGET_TO_PB[spec.stage.target]
    trajectory: list[TrajectoryPoint] = []
    contact_samples = onsets = 0
    previous = False
    for truth in truths:
        box = next((b.bbox for b in truth.boxes if b.target == target), None)
        x, y = (box.x + box.w / 2, box.y + box.h / 2) if box is not None else (None, None)
        trajectory.append(TrajectoryPoint(int(truth.seq), x, y, truth.wall_contact))
        contact_samples += truth.wall_contact
        onsets += truth.wall_contact and not previous
        previous = truth.wall_contact
    return TrialRecord(
        task=spec.stage.value,
        trial=spec.trial,
        start_seed=spec.start_seed,
        phantom_seed=spec.phantom_seed,
        success=outcome.success,
        steps=len(model_steps),
        end_reason=outcome.end_reason,
        infrastructure=outcome.infrastructure,
        fallbacks=dict(sorted(fallbacks.items())),
        actions=dict(sorted(actions.items())),
        wall_contact_samples=contact_samples,
        wall_contact_onsets=onsets,
        truth_samples=len(truths),
        latencies_ms=[round(v, 3) for v in latencies],
        trajectory=trajectory,
        startup_s=outcome.startup_s,
        wall_s=wall_s,
    )


def summarise(result: ClosedLoopResult) -> dict[str, Any]:
    """Per task and in total: trials, successes, SR, mean steps, fallbacks, wall contacts, latency."""
    out: dict[str, Any] = {}
    for key in [*result.tasks, "total"]:
        records = result.records if key == "total" else result.task_records(key)
        latencies = [v for r in records for v in r.latencies_ms]
        out[key] = {
            "trials": len(records),
            "successes": sum(r.success for r in records),
            "sr": (sum(r.success for r in records) / len(records)) if records else None,
            "mean_steps": statistics.fmean(r.steps for r in records) if records else None,
            "mean_steps_success": (
                statistics.fmean(r.steps for r in records if r.success) if any(r.success for r in records) else None
            ),
            "fallbacks": dict(sorted(sum((Counter(r.fallbacks) for r in records), Counter()).items())),
            "wall_contact_onsets": sum(r.wall_contact_onsets for r in records),
            "trials_with_wall_contact": sum(1 for r in records if r.wall_contact_samples),
            "infrastructure_failures": sum(r.infrastructure for r in records),
            "voided_attempts": sum(len(r.voided) for r in records),
            "latency_ms_p50": percentile(latencies, 50),
            "latency_ms_p99": percentile(latencies, 99),
            "decisions": len(latencies),
            "end_reasons": dict(Counter(_reason_kind(r.end_reason) for r in records)),
        }
    return out


def _reason_kind(reason: str) -> str:
    return reason.split(":")[0].split(" after")[0]


def _toml_value(value: object) -> str:
    """``value`` as the TOML literal ``bilivla … --set key=VALUE`` reads (strings, numbers, booleans)."""
    return json.dumps(value)
