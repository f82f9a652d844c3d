"""Generate the Python gRPC stubs from proto/ (``make proto`` into urbansg/v1/ of the checkout; the wheel build,
setup.py, into its build folder, with the .proto files beside them). Imports nothing of the project, so the
build can load it by path."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO / "proto"


class ProtoGenerationError(RuntimeError):
    """No .proto files, or protoc refused them (a build step: the project's error tree is not loaded here)."""


def generate(out_root: Path = REPO, proto_root: Path = PROTO_ROOT, copy_protos: bool = False) -> list[Path]:
    """Stubs of ``proto_root``/urbansg/v1/*.proto under ``out_root``/urbansg/v1 (and the .proto files, if asked)."""
    from grpc_tools import protoc
    import grpc_tools

    protos = sorted(Path(proto_root).glob("urbansg/v1/*.proto"))
    if not protos:
        raise ProtoGenerationError(f"no .proto files under {proto_root}/urbansg/v1")
    out_dir = Path(out_root) / "urbansg" / "v1"
    out_dir.mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = ["protoc", f"-I{proto_root}", f"-I{include}", f"--python_out={out_root}", f"--pyi_out={out_root}",
            f"--grpc_python_out={out_root}", *map(str, protos)]
    if protoc.main(args) != 0:
        raise ProtoGenerationError("protoc failed on " + ", ".join(p.name for p in protos))
    (out_dir / "__init__.py").write_text('"""Generated from proto/urbansg/v1 by urbansg.protogen; do not edit."""\n')
    if copy_protos:
        for p in protos:
            shutil.copy2(p, out_dir / p.name)
    return sorted(out_dir.glob("*_pb2*.py"))


if __name__ == "__main__":
    try:
        for path in generate():
            print(f"generated {path.relative_to(REPO)}", file=sys.stderr)
    except ProtoGenerationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
