"""Regenerates the committed gRPC stubs of proto/dap/v1/planner.proto into dap_client/pb/
(grpc_tools' bundled protoc; no protoc binary needed):

    python clients/python/generate.py            # rewrite dap_client/pb/planner_pb2*.py
    python clients/python/generate.py --check    # exit 1 if they differ from the proto

grpc_tools writes `from dap.v1 import planner_pb2` into the service stub; it becomes a relative
import, so the stubs live inside the package and need no top-level `dap` package."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]  # the repository: clients/python/generate.py
PROTO = ROOT / "proto"
OUT = HERE / "dap_client" / "pb"
FILES = ("planner_pb2.py", "planner_pb2_grpc.py")


def generate() -> dict[str, str]:
    """The stubs' text by file name, generated from PROTO now."""
    from grpc_tools import protoc

    with tempfile.TemporaryDirectory(prefix="dap-client-pb-") as out:
        rc = protoc.main(["protoc", f"-I{PROTO}", f"--python_out={out}", f"--grpc_python_out={out}",
                          str(PROTO / "dap/v1/planner.proto")])
        if rc != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {PROTO / 'dap/v1/planner.proto'} (status {rc})")
        texts = {name: (Path(out) / "dap" / "v1" / name).read_text() for name in FILES}
    texts["planner_pb2_grpc.py"] = texts["planner_pb2_grpc.py"].replace(
        "from dap.v1 import planner_pb2 as", "from . import planner_pb2 as")
    return texts


def stale() -> list[str]:
    """The committed stubs that differ from what the proto gives now."""
    return [name for name, text in generate().items()
            if not (OUT / name).exists() or (OUT / name).read_text() != text]


def main(argv: list[str]) -> int:
    if argv[1:] == ["--check"]:
        bad = stale()
        for name in bad:
            print(f"{OUT / name} is stale: run python clients/python/generate.py", file=sys.stderr)
        return 1 if bad else 0
    if argv[1:]:
        print(__doc__, file=sys.stderr)
        return 2
    for name, text in generate().items():
        (OUT / name).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
