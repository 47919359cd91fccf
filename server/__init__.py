"""The pose server (docs/SERVER.md)."""

import os

# onnxruntime's telemetry off (a device id under ~/.cache/Microsoft/DeveloperTools and uploads):
# read when onnxruntime starts, so set before anything in the server imports it. An explicit
# ORT_DISABLE_TELEMETRY=0 in the environment is kept.
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
