"""The server's configuration: flags and `PEPNET_*` environment variables (pydantic-settings).

Flags given to `pepnet serve` win over the environment, which wins over these defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from pepnet import BUNDLED_MODEL

MIB = 1024 * 1024


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PEPNET_", frozen=True, extra="forbid")

    # The model
    model: Path = Field(BUNDLED_MODEL, description="ONNX file exported by `pepnet export`")
    model_name: str = Field("pepnet", description="name of the model in /v2/models/{name} and requests")

    # The two front doors (port 0: the system picks a free port, logged at start)
    host: str = Field("127.0.0.1", description="address both doors listen on; 0.0.0.0 in a container")
    http_port: int = Field(8000, ge=0, le=65535, description="REST port, 0 for any free one")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port, 0 for any free one")

    # Connections (each door has its own cap; at start-up the soft file limit is raised to the hard
    # one, and caps that do not fit in it are lowered to fit)
    http_max_connections: int = Field(
        4096, ge=1, description="open REST connections; more are answered 503 and closed"
    )
    http_max_connections_per_client: int = Field(
        256, ge=1, description="open REST connections from one client address; more are answered 503"
    )
    http_probe_connections: int = Field(
        16,
        ge=0,
        description="REST connections over http_max_connections kept for health, readiness and metrics",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="time a client has to send a REST request's headers or finish gRPC's handshake",
    )
    http_body_timeout_s: float = Field(30.0, gt=0, description="time a REST client has to send a body")
    http_keepalive_timeout_s: float = Field(5.0, gt=0, description="idle REST keep-alive connections close")
    grpc_max_connections: int = Field(1024, ge=1, description="open gRPC connections; more are refused")
    grpc_max_streams: int = Field(
        128, ge=1, description="open StreamPoses calls, server-wide; more are refused (RESOURCE_EXHAUSTED)"
    )
    memory_budget_bytes: int = Field(
        256 * MIB,
        ge=MIB,
        description="bytes of windows read and not yet answered (queued, computing, or an answer a "
        "stream has not sent), server-wide; beyond it windows are refused (over_budget)",
    )

    # Parsing (off the event loop, so that a big body does not hold up health checks and other clients)
    parse_offload_bytes: int = Field(
        256 * 1024,
        ge=0,
        description="bodies from this size are parsed off the event loop: JSON in a parser process, "
        "protobuf in a thread",
    )
    parse_workers: int = Field(
        1, ge=0, description="parser processes for big JSON bodies (0: JSON in the thread too)"
    )

    # The dynamic batcher and onnxruntime
    max_batch: int = Field(32, ge=1, description="most windows in one model call")
    max_queue_delay_us: int = Field(1000, ge=0, description="longest a window waits for a batch to fill")
    queue_size: int = Field(512, ge=1, description="windows waiting at most; more are refused at once")
    request_timeout_s: float = Field(10.0, gt=0, description="deadline of a request that sets none")
    intra_op_threads: int = Field(0, ge=0, description="onnxruntime intra-op threads (0: one per core)")
    inter_op_threads: int = Field(1, ge=0, description="onnxruntime inter-op threads")
    providers: Annotated[tuple[str, ...], NoDecode] = Field(
        ("CPUExecutionProvider",),
        description="onnxruntime execution providers, comma-separated, first choice first; nodes a "
        "provider has no kernel for run on the next (CUDAExecutionProvider,CPUExecutionProvider: the "
        "onnxruntime-gpu package)",
    )

    # Input limits
    min_events: int | None = Field(None, ge=1, description="fewest events per window (default and floor: N)")
    max_events: int = Field(65536, ge=1, description="most events per window")
    max_windows: int = Field(64, ge=1, description="most windows per request")
    max_body_bytes: int = Field(8 * MIB, ge=1024, description="largest REST request body")
    grpc_max_message_bytes: int = Field(8 * MIB, ge=1024, description="largest gRPC message (both ways)")

    # Streams
    stream_max_in_flight: int = Field(
        32, ge=1, description="unanswered windows per stream before reading stops"
    )
    grpc_max_concurrent_streams: int = Field(16, ge=1, description="HTTP/2 streams per connection")
    grpc_keepalive_time_s: float = Field(30.0, gt=0, description="server pings an idle connection this often")
    grpc_keepalive_timeout_s: float = Field(10.0, gt=0, description="and closes it when no ack comes in time")
    grpc_min_client_ping_interval_s: float = Field(10.0, gt=0, description="fastest client keepalive allowed")
    grpc_max_connection_idle_s: float | None = Field(None, gt=0, description="close idle connections")
    grpc_max_connection_age_s: float | None = Field(
        None, gt=0, description="close connections this old (lets load balancers rebalance)"
    )

    # Shutdown
    shutdown_delay_s: float = Field(
        0.0, ge=0, description="after SIGTERM, keep serving this long with readiness false (LB notice)"
    )
    grace_period_s: float = Field(15.0, gt=0, description="time in-flight requests and streams get to finish")

    # Security
    auth_token: SecretStr | None = Field(None, description="bearer token both doors require, when set")
    auth_open_health: bool = Field(True, description="health and readiness answer without a token")
    auth_open_metrics: bool = Field(True, description="/metrics answers without a token")
    tls_cert: Path | None = Field(None, description="PEM certificate chain: TLS on both doors")
    tls_key: Path | None = Field(None, description="PEM private key of tls_cert")

    # Logs
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="debug, info, warning or error"
    )
    access_log: bool = Field(True, description="one JSON line per request")

    @field_validator("providers", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        return tuple(p.strip() for p in value.split(",")) if isinstance(value, str) else value

    @field_validator("providers")
    @classmethod
    def _available(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        import onnxruntime as ort  # here, not at import: `pepnet serve --help` reads these fields

        if not value:
            raise ValueError("must name at least one execution provider")
        available = ort.get_available_providers()
        for i, name in enumerate(value):
            if name not in available:
                raise ValueError(
                    f"must be providers this onnxruntime build has ({', '.join(available)}; the GPU "
                    f"ones come with the onnxruntime-gpu package in place of onnxruntime), "
                    f"got {name!r} at index {i}"
                )
        return value

    @model_validator(mode="after")
    def _check(self) -> ServerSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key: give both or neither")
        if self.http_port == self.grpc_port != 0:
            raise ValueError(
                f"http_port and grpc_port: the doors need a port each, got {self.http_port} for both"
            )
        if self.min_events is not None and self.min_events > self.max_events:
            raise ValueError(f"min_events: must be <= max_events ({self.max_events}), got {self.min_events}")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None
