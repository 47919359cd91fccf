"""Generate the KServe v2 gRPC messages (server/kserve_predict_v2_pb2.py and .pyi) from
server/kserve_predict_v2.proto (`python -m pepnet.server.kserve_gen [OUT_DIR]`).

protoc's module registers its file in protobuf's default pool; the one fix-up below puts it in a
pool of its own (`POOL`), because the package `inference` is also what Triton's client stubs
(tritonclient.grpc) register, with more messages, and one pool cannot hold both. Reflection
serves it from that pool too (server/kserve.py). tests/test_kserve.py regenerates into a temporary
folder and fails when the committed module differs.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE / "kserve_predict_v2.proto"
DEFAULT_POOL = "DESCRIPTOR = _descriptor_pool.Default().AddSerializedFile("
OWN_POOL = (
    "POOL = _descriptor_pool.DescriptorPool()  # not the default pool: see pepnet.server.kserve_gen\n"
    "DESCRIPTOR = POOL.AddSerializedFile("
)


def generate(out: Path) -> list[Path]:
    from grpc_tools import protoc  # a build tool (dev extra), not needed to serve

    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{HERE}", f"--python_out={tmp}", f"--pyi_out={tmp}", str(PROTO)]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {PROTO.name}")
        out.mkdir(parents=True, exist_ok=True)
        written = []
        for src in sorted(Path(tmp).iterdir()):
            text = src.read_text()
            if src.suffix == ".py":
                if text.count(DEFAULT_POOL) != 1:
                    raise RuntimeError(f"{src.name}: protoc's output changed, no {DEFAULT_POOL!r}")
                text = text.replace(DEFAULT_POOL, OWN_POOL)
            dst = out / src.name
            dst.write_text(text)
            written.append(dst)
    return written


if __name__ == "__main__":
    for path in generate(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE):
        print(path)
