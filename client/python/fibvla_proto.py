"""The FibVLA wire contract (proto/fibvla/v1/policy.proto) as Python modules.

On first import this compiles the .proto with grpc_tools.protoc into a cache
directory and exposes the generated modules:

    from fibvla_proto import policy_pb2
    obs = policy_pb2.Observation(session_id="s", step=0)

    import fibvla_proto
    grpc_stubs = fibvla_proto.grpc_module()      # policy_pb2_grpc (needs grpcio)

The cache key is the .proto's content hash plus the protobuf/grpc_tools
versions, so edits to the contract recompile automatically.

Environment:
    FIBVLA_PROTO        path of policy.proto (default: <repo>/proto/fibvla/v1/policy.proto)
    FIBVLA_PROTO_CACHE  cache root (default: $XDG_CACHE_HOME/fibvla or ~/.cache/fibvla)

Command line (compile into a directory of your choice, e.g. for packaging):
    python fibvla_proto.py --out DIR
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import pathlib
import shutil
import sys
import tempfile

_HERE = pathlib.Path(__file__).resolve().parent
_REL = "fibvla/v1/policy.proto"


def proto_path() -> pathlib.Path:
    env = os.environ.get("FIBVLA_PROTO")
    if env:
        return pathlib.Path(env).resolve()
    return _HERE.parent.parent / "proto" / _REL


def _proto_root(path: pathlib.Path) -> pathlib.Path:
    # .../proto/fibvla/v1/policy.proto -> .../proto (the import root the package name needs)
    root = path.parent.parent.parent
    if not (root / _REL).is_file():
        raise FileNotFoundError(
            f"{path} must live at <root>/{_REL} (package fibvla.v1); set FIBVLA_PROTO to such a file"
        )
    return root


def _cache_root() -> pathlib.Path:
    env = os.environ.get("FIBVLA_PROTO_CACHE")
    if env:
        return pathlib.Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (pathlib.Path(xdg) if xdg else pathlib.Path.home() / ".cache") / "fibvla"


def _versions() -> str:
    from importlib import metadata

    out = []
    for dist in ("protobuf", "grpcio-tools"):
        try:
            out.append(f"{dist}={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            out.append(f"{dist}=none")
    return ",".join(out)


def compile_proto(out_dir: str | os.PathLike, proto: str | os.PathLike | None = None, grpc: bool = True) -> pathlib.Path:
    """Runs protoc on the contract, writing <out_dir>/fibvla/v1/policy_pb2.py (and _grpc.py)."""
    try:
        from grpc_tools import protoc
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "fibvla_proto needs grpcio-tools to compile the contract (pip install grpcio-tools protobuf), "
            "or a precompiled directory in FIBVLA_PROTO_CACHE"
        ) from e
    import importlib.resources as resources

    path = pathlib.Path(proto).resolve() if proto else proto_path()
    root = _proto_root(path)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    well_known = str(resources.files("grpc_tools") / "_proto")
    args = ["grpc_tools.protoc", f"-I{root}", f"-I{well_known}", f"--python_out={out}", f"--pyi_out={out}"]
    if grpc:
        args.append(f"--grpc_python_out={out}")
    args.append(_REL)
    rc = protoc.main(args)
    if rc != 0:
        raise RuntimeError(f"protoc failed ({rc}) on {path}: {' '.join(args)}")
    return out


def _cached_dir() -> pathlib.Path:
    path = proto_path()
    digest = hashlib.sha256(path.read_bytes() + _versions().encode()).hexdigest()[:16]
    target = _cache_root() / f"proto-{digest}"
    if (target / "fibvla" / "v1" / "policy_pb2.py").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="proto-tmp-", dir=target.parent))
    try:
        compile_proto(tmp, path)
        try:
            tmp.rename(target)  # atomic: concurrent first imports race safely
        except OSError:
            if not (target / "fibvla" / "v1" / "policy_pb2.py").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def _load():
    directory = str(_cached_dir())
    if directory not in sys.path:
        sys.path.insert(0, directory)
    return importlib.import_module("fibvla.v1.policy_pb2")


policy_pb2 = _load()


def grpc_module():
    """The generated gRPC stubs (policy_pb2_grpc); requires grpcio."""
    return importlib.import_module("fibvla.v1.policy_pb2_grpc")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="compile into this directory instead of the cache")
    ap.add_argument("--proto", help="path of policy.proto")
    args = ap.parse_args(argv)
    if args.out:
        print(compile_proto(args.out, args.proto))
    else:
        print(pathlib.Path(policy_pb2.__file__).parent.parent.parent)
    return 0


if __name__ == "__main__":
    sys.exit(main())
