"""Generate the Python gRPC stubs from proto/ into urbansg/v1/ (run by the build: `make proto`)."""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO / "proto"


def generate() -> list[Path]:
    from grpc_tools import protoc
    import grpc_tools

    protos = sorted(PROTO_ROOT.glob("urbansg/v1/*.proto"))
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = ["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={REPO}", f"--pyi_out={REPO}",
            f"--grpc_python_out={REPO}", *map(str, protos)]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed on " + ", ".join(p.name for p in protos))
    out_dir = REPO / "urbansg" / "v1"
    (out_dir / "__init__.py").write_text('"""Generated from proto/urbansg/v1 by urbansg.protogen; do not edit."""\n')
    return sorted(out_dir.glob("*_pb2*.py"))


if __name__ == "__main__":
    for path in generate():
        print(f"generated {path.relative_to(REPO)}", file=sys.stderr)
