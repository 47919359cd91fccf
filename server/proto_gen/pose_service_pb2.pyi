from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class EventWindow(_message.Message):
    __slots__ = ("num_events", "t", "x", "y", "p", "seq")
    NUM_EVENTS_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    P_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    num_events: int
    t: bytes
    x: bytes
    y: bytes
    p: bytes
    seq: int
    def __init__(self, num_events: _Optional[int] = ..., t: _Optional[bytes] = ..., x: _Optional[bytes] = ..., y: _Optional[bytes] = ..., p: _Optional[bytes] = ..., seq: _Optional[int] = ...) -> None: ...

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("seq", "timestamp_us", "translation", "quaternion", "euler", "compute_us", "queue_us", "batch_size")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_US_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_FIELD_NUMBER: _ClassVar[int]
    EULER_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_US_FIELD_NUMBER: _ClassVar[int]
    QUEUE_US_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    timestamp_us: int
    translation: Vector3
    quaternion: Quaternion
    euler: Vector3
    compute_us: int
    queue_us: int
    batch_size: int
    def __init__(self, seq: _Optional[int] = ..., timestamp_us: _Optional[int] = ..., translation: _Optional[_Union[Vector3, _Mapping]] = ..., quaternion: _Optional[_Union[Quaternion, _Mapping]] = ..., euler: _Optional[_Union[Vector3, _Mapping]] = ..., compute_us: _Optional[int] = ..., queue_us: _Optional[int] = ..., batch_size: _Optional[int] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("windows", "model")
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    windows: _containers.RepeatedCompositeFieldContainer[EventWindow]
    model: str
    def __init__(self, windows: _Optional[_Iterable[_Union[EventWindow, _Mapping]]] = ..., model: _Optional[str] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("poses", "model")
    POSES_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    poses: _containers.RepeatedCompositeFieldContainer[Pose]
    model: str
    def __init__(self, poses: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., model: _Optional[str] = ...) -> None: ...

class StreamPosesRequest(_message.Message):
    __slots__ = ("window",)
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    window: EventWindow
    def __init__(self, window: _Optional[_Union[EventWindow, _Mapping]] = ...) -> None: ...

class WindowError(_message.Message):
    __slots__ = ("seq", "code", "field", "message", "reason")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    seq: int
    code: int
    field: str
    message: str
    reason: str
    def __init__(self, seq: _Optional[int] = ..., code: _Optional[int] = ..., field: _Optional[str] = ..., message: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class StreamPosesResponse(_message.Message):
    __slots__ = ("pose", "error")
    POSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    pose: Pose
    error: WindowError
    def __init__(self, pose: _Optional[_Union[Pose, _Mapping]] = ..., error: _Optional[_Union[WindowError, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "variant", "sensor_width", "sensor_height", "num_points", "version", "sha256", "min_events", "max_events", "max_windows", "max_batch", "max_message_bytes", "git_commit", "training_data_json", "scene")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    SENSOR_WIDTH_FIELD_NUMBER: _ClassVar[int]
    SENSOR_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    MIN_EVENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_EVENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_WINDOWS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    GIT_COMMIT_FIELD_NUMBER: _ClassVar[int]
    TRAINING_DATA_JSON_FIELD_NUMBER: _ClassVar[int]
    SCENE_FIELD_NUMBER: _ClassVar[int]
    name: str
    variant: str
    sensor_width: int
    sensor_height: int
    num_points: int
    version: str
    sha256: str
    min_events: int
    max_events: int
    max_windows: int
    max_batch: int
    max_message_bytes: int
    git_commit: str
    training_data_json: str
    scene: str
    def __init__(self, name: _Optional[str] = ..., variant: _Optional[str] = ..., sensor_width: _Optional[int] = ..., sensor_height: _Optional[int] = ..., num_points: _Optional[int] = ..., version: _Optional[str] = ..., sha256: _Optional[str] = ..., min_events: _Optional[int] = ..., max_events: _Optional[int] = ..., max_windows: _Optional[int] = ..., max_batch: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., git_commit: _Optional[str] = ..., training_data_json: _Optional[str] = ..., scene: _Optional[str] = ...) -> None: ...
