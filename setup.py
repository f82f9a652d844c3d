"""The wheel carries the generated gRPC stubs and the .proto files: build_py generates them from proto/ into the
build folder (urbansg/v1 is not in the source tree; `make proto` makes it for a checkout). Everything else is in
pyproject.toml."""
import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class BuildPyWithStubs(build_py):
    def run(self):
        super().run()
        spec = importlib.util.spec_from_file_location("urbansg_protogen", ROOT / "urbansg" / "protogen.py")
        protogen = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(protogen)
        protogen.generate(Path(self.build_lib), ROOT / "proto", copy_protos=True)


setup(cmdclass={"build_py": BuildPyWithStubs})
