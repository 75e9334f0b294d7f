"""Generates the Python stubs for lavira.v1 from ../../proto with grpcio-tools."""
import pathlib
import sys

from grpc_tools import protoc

HERE = pathlib.Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"
OUT = HERE / "lavira_client" / "generated"


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "__init__.py").write_text("")
    proto = PROTO_ROOT / "lavira" / "v1" / "navigation.proto"
    import grpc_tools

    include = pathlib.Path(grpc_tools.__file__).parent / "_proto"
    code = protoc.main([
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={OUT}",
        f"--grpc_python_out={OUT}",
        str(proto),
    ])
    if code != 0:
        return code
    # protoc writes `from lavira.v1 import ...`; make the package importable as it lays out.
    for pkg in [OUT / "lavira", OUT / "lavira" / "v1"]:
        (pkg / "__init__.py").touch()
    return 0


if __name__ == "__main__":
    sys.exit(main())
