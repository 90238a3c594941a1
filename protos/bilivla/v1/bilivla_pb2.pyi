from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Action(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTION_UNSPECIFIED: _ClassVar[Action]
    ACTION_LEFT_UP: _ClassVar[Action]
    ACTION_LEFT_DOWN: _ClassVar[Action]
    ACTION_RIGHT_UP: _ClassVar[Action]
    ACTION_RIGHT_DOWN: _ClassVar[Action]
    ACTION_LEFT: _ClassVar[Action]
    ACTION_RIGHT: _ClassVar[Action]
    ACTION_UP: _ClassVar[Action]
    ACTION_DOWN: _ClassVar[Action]
    ACTION_FORWARD: _ClassVar[Action]
    ACTION_BACKWARD: _ClassVar[Action]
    ACTION_STOP: _ClassVar[Action]

class Stage(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STAGE_UNSPECIFIED: _ClassVar[Stage]
    STAGE_ENTRY_NAVIGATION: _ClassVar[Stage]
    STAGE_LUMEN_TRAVERSAL: _ClassVar[Stage]
    STAGE_CALCULUS_LOCALISATION: _ClassVar[Stage]

class Target(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TARGET_UNSPECIFIED: _ClassVar[Target]
    TARGET_PAPILLA: _ClassVar[Target]
    TARGET_LUMEN: _ClassVar[Target]
    TARGET_CALCULUS: _ClassVar[Target]
    TARGET_WALL: _ClassVar[Target]

class Mode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODE_UNSPECIFIED: _ClassVar[Mode]
    MODE_IDLE: _ClassVar[Mode]
    MODE_AUTONOMOUS: _ClassVar[Mode]
    MODE_PAUSED: _ClassVar[Mode]
    MODE_FALLBACK: _ClassVar[Mode]
    MODE_FAULT: _ClassVar[Mode]
    MODE_ESTOP: _ClassVar[Mode]

class FallbackReason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FALLBACK_NONE: _ClassVar[FallbackReason]
    FALLBACK_DEADLINE_MISS: _ClassVar[FallbackReason]
    FALLBACK_NO_SERVER: _ClassVar[FallbackReason]
    FALLBACK_MALFORMED: _ClassVar[FallbackReason]
    FALLBACK_STALE: _ClassVar[FallbackReason]
    FALLBACK_WRONG_EPOCH: _ClassVar[FallbackReason]
    FALLBACK_FORMAT_FAILURE: _ClassVar[FallbackReason]
    FALLBACK_WALL_CONTACT_MODEL: _ClassVar[FallbackReason]
    FALLBACK_WALL_CONTACT_LOCAL: _ClassVar[FallbackReason]
    FALLBACK_CAMERA_STALE: _ClassVar[FallbackReason]
    FALLBACK_EXHAUSTED: _ClassVar[FallbackReason]
    FALLBACK_SERVER_ERROR: _ClassVar[FallbackReason]
    FALLBACK_DRIVE_FAULT: _ClassVar[FallbackReason]
    FALLBACK_UNACCEPTED_MODEL: _ClassVar[FallbackReason]
    FALLBACK_WALL_CONTACT_LIMIT: _ClassVar[FallbackReason]
    FALLBACK_UNAUTHENTICATED: _ClassVar[FallbackReason]
    FALLBACK_CONFLICTING_REPLIES: _ClassVar[FallbackReason]

class DecisionStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DECISION_STATUS_UNSPECIFIED: _ClassVar[DecisionStatus]
    DECISION_OK: _ClassVar[DecisionStatus]
    DECISION_FORMAT_FAILURE: _ClassVar[DecisionStatus]
    DECISION_DEADLINE_EXCEEDED: _ClassVar[DecisionStatus]
    DECISION_SERVER_ERROR: _ClassVar[DecisionStatus]
    DECISION_BAD_REQUEST: _ClassVar[DecisionStatus]

class ControlCommand(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTROL_UNSPECIFIED: _ClassVar[ControlCommand]
    CONTROL_ENABLE: _ClassVar[ControlCommand]
    CONTROL_PAUSE: _ClassVar[ControlCommand]
    CONTROL_RESUME: _ClassVar[ControlCommand]
    CONTROL_ESTOP: _ClassVar[ControlCommand]
    CONTROL_RESET: _ClassVar[ControlCommand]

class DrivePowerState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DRIVE_STATE_UNKNOWN: _ClassVar[DrivePowerState]
    DRIVE_STATE_NOT_READY_TO_SWITCH_ON: _ClassVar[DrivePowerState]
    DRIVE_STATE_SWITCH_ON_DISABLED: _ClassVar[DrivePowerState]
    DRIVE_STATE_READY_TO_SWITCH_ON: _ClassVar[DrivePowerState]
    DRIVE_STATE_SWITCHED_ON: _ClassVar[DrivePowerState]
    DRIVE_STATE_OPERATION_ENABLED: _ClassVar[DrivePowerState]
    DRIVE_STATE_QUICK_STOP_ACTIVE: _ClassVar[DrivePowerState]
    DRIVE_STATE_FAULT_REACTION_ACTIVE: _ClassVar[DrivePowerState]
    DRIVE_STATE_FAULT: _ClassVar[DrivePowerState]

class ModelOp(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODEL_OP_UNSPECIFIED: _ClassVar[ModelOp]
    MODEL_OP_LIST: _ClassVar[ModelOp]
    MODEL_OP_STATUS: _ClassVar[ModelOp]
    MODEL_OP_LOAD: _ClassVar[ModelOp]
    MODEL_OP_ACTIVATE: _ClassVar[ModelOp]
    MODEL_OP_ROLLBACK: _ClassVar[ModelOp]
    MODEL_OP_UNLOAD: _ClassVar[ModelOp]
    MODEL_OP_SHADOW: _ClassVar[ModelOp]

class VersionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    VERSION_STATE_UNSPECIFIED: _ClassVar[VersionState]
    VERSION_STATE_AVAILABLE: _ClassVar[VersionState]
    VERSION_STATE_LOADED: _ClassVar[VersionState]
    VERSION_STATE_ACTIVE: _ClassVar[VersionState]
    VERSION_STATE_SHADOW: _ClassVar[VersionState]
ACTION_UNSPECIFIED: Action
ACTION_LEFT_UP: Action
ACTION_LEFT_DOWN: Action
ACTION_RIGHT_UP: Action
ACTION_RIGHT_DOWN: Action
ACTION_LEFT: Action
ACTION_RIGHT: Action
ACTION_UP: Action
ACTION_DOWN: Action
ACTION_FORWARD: Action
ACTION_BACKWARD: Action
ACTION_STOP: Action
STAGE_UNSPECIFIED: Stage
STAGE_ENTRY_NAVIGATION: Stage
STAGE_LUMEN_TRAVERSAL: Stage
STAGE_CALCULUS_LOCALISATION: Stage
TARGET_UNSPECIFIED: Target
TARGET_PAPILLA: Target
TARGET_LUMEN: Target
TARGET_CALCULUS: Target
TARGET_WALL: Target
MODE_UNSPECIFIED: Mode
MODE_IDLE: Mode
MODE_AUTONOMOUS: Mode
MODE_PAUSED: Mode
MODE_FALLBACK: Mode
MODE_FAULT: Mode
MODE_ESTOP: Mode
FALLBACK_NONE: FallbackReason
FALLBACK_DEADLINE_MISS: FallbackReason
FALLBACK_NO_SERVER: FallbackReason
FALLBACK_MALFORMED: FallbackReason
FALLBACK_STALE: FallbackReason
FALLBACK_WRONG_EPOCH: FallbackReason
FALLBACK_FORMAT_FAILURE: FallbackReason
FALLBACK_WALL_CONTACT_MODEL: FallbackReason
FALLBACK_WALL_CONTACT_LOCAL: FallbackReason
FALLBACK_CAMERA_STALE: FallbackReason
FALLBACK_EXHAUSTED: FallbackReason
FALLBACK_SERVER_ERROR: FallbackReason
FALLBACK_DRIVE_FAULT: FallbackReason
FALLBACK_UNACCEPTED_MODEL: FallbackReason
FALLBACK_WALL_CONTACT_LIMIT: FallbackReason
FALLBACK_UNAUTHENTICATED: FallbackReason
FALLBACK_CONFLICTING_REPLIES: FallbackReason
DECISION_STATUS_UNSPECIFIED: DecisionStatus
DECISION_OK: DecisionStatus
DECISION_FORMAT_FAILURE: DecisionStatus
DECISION_DEADLINE_EXCEEDED: DecisionStatus
DECISION_SERVER_ERROR: DecisionStatus
DECISION_BAD_REQUEST: DecisionStatus
CONTROL_UNSPECIFIED: ControlCommand
CONTROL_ENABLE: ControlCommand
CONTROL_PAUSE: ControlCommand
CONTROL_RESUME: ControlCommand
CONTROL_ESTOP: ControlCommand
CONTROL_RESET: ControlCommand
DRIVE_STATE_UNKNOWN: DrivePowerState
DRIVE_STATE_NOT_READY_TO_SWITCH_ON: DrivePowerState
DRIVE_STATE_SWITCH_ON_DISABLED: DrivePowerState
DRIVE_STATE_READY_TO_SWITCH_ON: DrivePowerState
DRIVE_STATE_SWITCHED_ON: DrivePowerState
DRIVE_STATE_OPERATION_ENABLED: DrivePowerState
DRIVE_STATE_QUICK_STOP_ACTIVE: DrivePowerState
DRIVE_STATE_FAULT_REACTION_ACTIVE: DrivePowerState
DRIVE_STATE_FAULT: DrivePowerState
MODEL_OP_UNSPECIFIED: ModelOp
MODEL_OP_LIST: ModelOp
MODEL_OP_STATUS: ModelOp
MODEL_OP_LOAD: ModelOp
MODEL_OP_ACTIVATE: ModelOp
MODEL_OP_ROLLBACK: ModelOp
MODEL_OP_UNLOAD: ModelOp
MODEL_OP_SHADOW: ModelOp
VERSION_STATE_UNSPECIFIED: VersionState
VERSION_STATE_AVAILABLE: VersionState
VERSION_STATE_LOADED: VersionState
VERSION_STATE_ACTIVE: VersionState
VERSION_STATE_SHADOW: VersionState

class JointState(_message.Message):
    __slots__ = ("theta_x", "theta_y", "theta_z")
    THETA_X_FIELD_NUMBER: _ClassVar[int]
    THETA_Y_FIELD_NUMBER: _ClassVar[int]
    THETA_Z_FIELD_NUMBER: _ClassVar[int]
    theta_x: float
    theta_y: float
    theta_z: float
    def __init__(self, theta_x: _Optional[float] = ..., theta_y: _Optional[float] = ..., theta_z: _Optional[float] = ...) -> None: ...

class BoundingBox(_message.Message):
    __slots__ = ("x", "y", "w", "h")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    H_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    w: float
    h: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., w: _Optional[float] = ..., h: _Optional[float] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("name", "version", "digest")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    DIGEST_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    digest: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., digest: _Optional[str] = ...) -> None: ...

class ServerTimings(_message.Message):
    __slots__ = ("server_id", "queue_s", "preprocess_s", "inference_s", "total_s", "batch_size", "prefill_s", "decode_s", "forward_passes", "prompt_tokens", "generated_tokens")
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    QUEUE_S_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_S_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_S_FIELD_NUMBER: _ClassVar[int]
    TOTAL_S_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    PREFILL_S_FIELD_NUMBER: _ClassVar[int]
    DECODE_S_FIELD_NUMBER: _ClassVar[int]
    FORWARD_PASSES_FIELD_NUMBER: _ClassVar[int]
    PROMPT_TOKENS_FIELD_NUMBER: _ClassVar[int]
    GENERATED_TOKENS_FIELD_NUMBER: _ClassVar[int]
    server_id: str
    queue_s: float
    preprocess_s: float
    inference_s: float
    total_s: float
    batch_size: int
    prefill_s: float
    decode_s: float
    forward_passes: int
    prompt_tokens: int
    generated_tokens: int
    def __init__(self, server_id: _Optional[str] = ..., queue_s: _Optional[float] = ..., preprocess_s: _Optional[float] = ..., inference_s: _Optional[float] = ..., total_s: _Optional[float] = ..., batch_size: _Optional[int] = ..., prefill_s: _Optional[float] = ..., decode_s: _Optional[float] = ..., forward_passes: _Optional[int] = ..., prompt_tokens: _Optional[int] = ..., generated_tokens: _Optional[int] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("cart_id", "epoch", "seq", "capture_mono_ns", "stage", "instruction", "jpeg", "width", "height", "joints", "deadline_s", "frame_id")
    CART_ID_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    JPEG_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    cart_id: str
    epoch: int
    seq: int
    capture_mono_ns: int
    stage: Stage
    instruction: str
    jpeg: bytes
    width: int
    height: int
    joints: JointState
    deadline_s: float
    frame_id: int
    def __init__(self, cart_id: _Optional[str] = ..., epoch: _Optional[int] = ..., seq: _Optional[int] = ..., capture_mono_ns: _Optional[int] = ..., stage: _Optional[_Union[Stage, str]] = ..., instruction: _Optional[str] = ..., jpeg: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., joints: _Optional[_Union[JointState, _Mapping]] = ..., deadline_s: _Optional[float] = ..., frame_id: _Optional[int] = ...) -> None: ...

class Decision(_message.Message):
    __slots__ = ("cart_id", "epoch", "seq", "status", "target", "bbox", "action", "model", "timings", "error", "raw_output", "observation_sha256")
    CART_ID_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    RAW_OUTPUT_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_SHA256_FIELD_NUMBER: _ClassVar[int]
    cart_id: str
    epoch: int
    seq: int
    status: DecisionStatus
    target: Target
    bbox: BoundingBox
    action: Action
    model: ModelRef
    timings: ServerTimings
    error: str
    raw_output: str
    observation_sha256: bytes
    def __init__(self, cart_id: _Optional[str] = ..., epoch: _Optional[int] = ..., seq: _Optional[int] = ..., status: _Optional[_Union[DecisionStatus, str]] = ..., target: _Optional[_Union[Target, str]] = ..., bbox: _Optional[_Union[BoundingBox, _Mapping]] = ..., action: _Optional[_Union[Action, str]] = ..., model: _Optional[_Union[ModelRef, _Mapping]] = ..., timings: _Optional[_Union[ServerTimings, _Mapping]] = ..., error: _Optional[str] = ..., raw_output: _Optional[str] = ..., observation_sha256: _Optional[bytes] = ...) -> None: ...

class SignedDecision(_message.Message):
    __slots__ = ("decision", "signature", "server_id")
    DECISION_FIELD_NUMBER: _ClassVar[int]
    SIGNATURE_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    decision: bytes
    signature: bytes
    server_id: str
    def __init__(self, decision: _Optional[bytes] = ..., signature: _Optional[bytes] = ..., server_id: _Optional[str] = ...) -> None: ...

class StageCommand(_message.Message):
    __slots__ = ("stage", "instruction", "operator_id")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    OPERATOR_ID_FIELD_NUMBER: _ClassVar[int]
    stage: Stage
    instruction: str
    operator_id: str
    def __init__(self, stage: _Optional[_Union[Stage, str]] = ..., instruction: _Optional[str] = ..., operator_id: _Optional[str] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("command", "operator_id", "reason")
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    OPERATOR_ID_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    command: ControlCommand
    operator_id: str
    reason: str
    def __init__(self, command: _Optional[_Union[ControlCommand, str]] = ..., operator_id: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class DriveReport(_message.Message):
    __slots__ = ("node_id", "label", "state", "position_known", "position_counts", "heartbeat_age_s", "nmt_state", "quick_stop_option")
    NODE_ID_FIELD_NUMBER: _ClassVar[int]
    LABEL_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    POSITION_KNOWN_FIELD_NUMBER: _ClassVar[int]
    POSITION_COUNTS_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_AGE_S_FIELD_NUMBER: _ClassVar[int]
    NMT_STATE_FIELD_NUMBER: _ClassVar[int]
    QUICK_STOP_OPTION_FIELD_NUMBER: _ClassVar[int]
    node_id: int
    label: str
    state: DrivePowerState
    position_known: bool
    position_counts: int
    heartbeat_age_s: float
    nmt_state: str
    quick_stop_option: int
    def __init__(self, node_id: _Optional[int] = ..., label: _Optional[str] = ..., state: _Optional[_Union[DrivePowerState, str]] = ..., position_known: _Optional[bool] = ..., position_counts: _Optional[int] = ..., heartbeat_age_s: _Optional[float] = ..., nmt_state: _Optional[str] = ..., quick_stop_option: _Optional[int] = ...) -> None: ...

class EdgeState(_message.Message):
    __slots__ = ("cart_id", "mode", "stage", "joints", "joints_actual", "last_fallback", "fallback_steps", "fault", "server_alive", "model", "epoch", "seq", "state_mono_ns", "steps", "joints_actual_known", "drives")
    CART_ID_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    JOINTS_ACTUAL_FIELD_NUMBER: _ClassVar[int]
    LAST_FALLBACK_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_STEPS_FIELD_NUMBER: _ClassVar[int]
    FAULT_FIELD_NUMBER: _ClassVar[int]
    SERVER_ALIVE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STATE_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    JOINTS_ACTUAL_KNOWN_FIELD_NUMBER: _ClassVar[int]
    DRIVES_FIELD_NUMBER: _ClassVar[int]
    cart_id: str
    mode: Mode
    stage: Stage
    joints: JointState
    joints_actual: JointState
    last_fallback: FallbackReason
    fallback_steps: int
    fault: str
    server_alive: bool
    model: ModelRef
    epoch: int
    seq: int
    state_mono_ns: int
    steps: int
    joints_actual_known: bool
    drives: _containers.RepeatedCompositeFieldContainer[DriveReport]
    def __init__(self, cart_id: _Optional[str] = ..., mode: _Optional[_Union[Mode, str]] = ..., stage: _Optional[_Union[Stage, str]] = ..., joints: _Optional[_Union[JointState, _Mapping]] = ..., joints_actual: _Optional[_Union[JointState, _Mapping]] = ..., last_fallback: _Optional[_Union[FallbackReason, str]] = ..., fallback_steps: _Optional[int] = ..., fault: _Optional[str] = ..., server_alive: _Optional[bool] = ..., model: _Optional[_Union[ModelRef, _Mapping]] = ..., epoch: _Optional[int] = ..., seq: _Optional[int] = ..., state_mono_ns: _Optional[int] = ..., steps: _Optional[int] = ..., joints_actual_known: _Optional[bool] = ..., drives: _Optional[_Iterable[_Union[DriveReport, _Mapping]]] = ...) -> None: ...

class ExecutedDecision(_message.Message):
    __slots__ = ("cart_id", "epoch", "seq", "decision", "requested_action", "executed_action", "reason", "requested", "sent", "clamped", "mode", "decision_latency_s", "stage", "sent_mono_ns", "frame_id")
    CART_ID_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    DECISION_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_ACTION_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_ACTION_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_FIELD_NUMBER: _ClassVar[int]
    SENT_FIELD_NUMBER: _ClassVar[int]
    CLAMPED_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    DECISION_LATENCY_S_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    SENT_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    cart_id: str
    epoch: int
    seq: int
    decision: Decision
    requested_action: Action
    executed_action: Action
    reason: FallbackReason
    requested: JointState
    sent: JointState
    clamped: bool
    mode: Mode
    decision_latency_s: float
    stage: Stage
    sent_mono_ns: int
    frame_id: int
    def __init__(self, cart_id: _Optional[str] = ..., epoch: _Optional[int] = ..., seq: _Optional[int] = ..., decision: _Optional[_Union[Decision, _Mapping]] = ..., requested_action: _Optional[_Union[Action, str]] = ..., executed_action: _Optional[_Union[Action, str]] = ..., reason: _Optional[_Union[FallbackReason, str]] = ..., requested: _Optional[_Union[JointState, _Mapping]] = ..., sent: _Optional[_Union[JointState, _Mapping]] = ..., clamped: _Optional[bool] = ..., mode: _Optional[_Union[Mode, str]] = ..., decision_latency_s: _Optional[float] = ..., stage: _Optional[_Union[Stage, str]] = ..., sent_mono_ns: _Optional[int] = ..., frame_id: _Optional[int] = ...) -> None: ...

class TargetBox(_message.Message):
    __slots__ = ("target", "bbox")
    TARGET_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    target: Target
    bbox: BoundingBox
    def __init__(self, target: _Optional[_Union[Target, str]] = ..., bbox: _Optional[_Union[BoundingBox, _Mapping]] = ...) -> None: ...

class SimTruth(_message.Message):
    __slots__ = ("cart_id", "seq", "wall_contact", "entry_reached", "calculus_discovered", "calculus_centred", "boxes", "joints", "depth_mm", "frame_id")
    CART_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    WALL_CONTACT_FIELD_NUMBER: _ClassVar[int]
    ENTRY_REACHED_FIELD_NUMBER: _ClassVar[int]
    CALCULUS_DISCOVERED_FIELD_NUMBER: _ClassVar[int]
    CALCULUS_CENTRED_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_MM_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    cart_id: str
    seq: int
    wall_contact: bool
    entry_reached: bool
    calculus_discovered: bool
    calculus_centred: bool
    boxes: _containers.RepeatedCompositeFieldContainer[TargetBox]
    joints: JointState
    depth_mm: float
    frame_id: int
    def __init__(self, cart_id: _Optional[str] = ..., seq: _Optional[int] = ..., wall_contact: _Optional[bool] = ..., entry_reached: _Optional[bool] = ..., calculus_discovered: _Optional[bool] = ..., calculus_centred: _Optional[bool] = ..., boxes: _Optional[_Iterable[_Union[TargetBox, _Mapping]]] = ..., joints: _Optional[_Union[JointState, _Mapping]] = ..., depth_mm: _Optional[float] = ..., frame_id: _Optional[int] = ...) -> None: ...

class ModelCommand(_message.Message):
    __slots__ = ("op", "version", "force", "requested_by", "warm_up", "stop")
    OP_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    FORCE_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_BY_FIELD_NUMBER: _ClassVar[int]
    WARM_UP_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    op: ModelOp
    version: str
    force: bool
    requested_by: str
    warm_up: int
    stop: bool
    def __init__(self, op: _Optional[_Union[ModelOp, str]] = ..., version: _Optional[str] = ..., force: _Optional[bool] = ..., requested_by: _Optional[str] = ..., warm_up: _Optional[int] = ..., stop: _Optional[bool] = ...) -> None: ...

class ModelVersion(_message.Message):
    __slots__ = ("ref", "backend", "state", "created", "notes", "has_evaluation", "miou", "pr", "sr", "load_s", "previous")
    REF_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    NOTES_FIELD_NUMBER: _ClassVar[int]
    HAS_EVALUATION_FIELD_NUMBER: _ClassVar[int]
    MIOU_FIELD_NUMBER: _ClassVar[int]
    PR_FIELD_NUMBER: _ClassVar[int]
    SR_FIELD_NUMBER: _ClassVar[int]
    LOAD_S_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_FIELD_NUMBER: _ClassVar[int]
    ref: ModelRef
    backend: str
    state: VersionState
    created: str
    notes: str
    has_evaluation: bool
    miou: float
    pr: float
    sr: float
    load_s: float
    previous: bool
    def __init__(self, ref: _Optional[_Union[ModelRef, _Mapping]] = ..., backend: _Optional[str] = ..., state: _Optional[_Union[VersionState, str]] = ..., created: _Optional[str] = ..., notes: _Optional[str] = ..., has_evaluation: _Optional[bool] = ..., miou: _Optional[float] = ..., pr: _Optional[float] = ..., sr: _Optional[float] = ..., load_s: _Optional[float] = ..., previous: _Optional[bool] = ...) -> None: ...

class ActionPair(_message.Message):
    __slots__ = ("active", "shadow", "count")
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    SHADOW_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    active: Action
    shadow: Action
    count: int
    def __init__(self, active: _Optional[_Union[Action, str]] = ..., shadow: _Optional[_Union[Action, str]] = ..., count: _Optional[int] = ...) -> None: ...

class ShadowReport(_message.Message):
    __slots__ = ("shadow", "compared", "agreed", "mean_iou", "shadow_failures", "confusion", "target_agreed")
    SHADOW_FIELD_NUMBER: _ClassVar[int]
    COMPARED_FIELD_NUMBER: _ClassVar[int]
    AGREED_FIELD_NUMBER: _ClassVar[int]
    MEAN_IOU_FIELD_NUMBER: _ClassVar[int]
    SHADOW_FAILURES_FIELD_NUMBER: _ClassVar[int]
    CONFUSION_FIELD_NUMBER: _ClassVar[int]
    TARGET_AGREED_FIELD_NUMBER: _ClassVar[int]
    shadow: ModelRef
    compared: int
    agreed: int
    mean_iou: float
    shadow_failures: int
    confusion: _containers.RepeatedCompositeFieldContainer[ActionPair]
    target_agreed: int
    def __init__(self, shadow: _Optional[_Union[ModelRef, _Mapping]] = ..., compared: _Optional[int] = ..., agreed: _Optional[int] = ..., mean_iou: _Optional[float] = ..., shadow_failures: _Optional[int] = ..., confusion: _Optional[_Iterable[_Union[ActionPair, _Mapping]]] = ..., target_agreed: _Optional[int] = ...) -> None: ...

class ModelStatus(_message.Message):
    __slots__ = ("ok", "error", "server_id", "active", "previous", "shadow", "versions", "shadow_report", "problems", "message")
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_FIELD_NUMBER: _ClassVar[int]
    SHADOW_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    SHADOW_REPORT_FIELD_NUMBER: _ClassVar[int]
    PROBLEMS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    error: str
    server_id: str
    active: ModelRef
    previous: ModelRef
    shadow: ModelRef
    versions: _containers.RepeatedCompositeFieldContainer[ModelVersion]
    shadow_report: ShadowReport
    problems: _containers.RepeatedScalarFieldContainer[str]
    message: str
    def __init__(self, ok: _Optional[bool] = ..., error: _Optional[str] = ..., server_id: _Optional[str] = ..., active: _Optional[_Union[ModelRef, _Mapping]] = ..., previous: _Optional[_Union[ModelRef, _Mapping]] = ..., shadow: _Optional[_Union[ModelRef, _Mapping]] = ..., versions: _Optional[_Iterable[_Union[ModelVersion, _Mapping]]] = ..., shadow_report: _Optional[_Union[ShadowReport, _Mapping]] = ..., problems: _Optional[_Iterable[str]] = ..., message: _Optional[str] = ...) -> None: ...
