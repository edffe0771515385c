#!/usr/bin/env bash
# Generate the Python code of proto/classroom/v1/teacher.proto into teacher_service/api/.
#
#   proto/generate.sh            # regenerate the committed files
#   proto/generate.sh OUT_DIR    # write them to OUT_DIR instead (the drift test does this)
#
# Pinned generators (pyproject's dev extras): grpcio-tools==1.85.1, mypy-protobuf==5.1.0.
# protoc lays files out by package (classroom/v1/...); we flatten them into one module
# directory and rewrite the one import line that points at the package path.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/teacher_service/api}"
python="${PYTHON:-$root/.venv/bin/python}"

expected_tools="1.85.1"
expected_mypy_protobuf="5.1.0"
versions="$("$python" - <<'PY'
from importlib.metadata import version
print(version("grpcio-tools"), version("mypy-protobuf"))
PY
)"
if [[ "$versions" != "$expected_tools $expected_mypy_protobuf" ]]; then
  echo "generate.sh: need grpcio-tools==$expected_tools and mypy-protobuf==$expected_mypy_protobuf," \
    "found: $versions" >&2
  exit 1
fi

plugin_dir="$(dirname "$python")"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

"$python" -m grpc_tools.protoc \
  --proto_path="$root/proto" \
  --plugin=protoc-gen-mypy="$plugin_dir/protoc-gen-mypy" \
  --plugin=protoc-gen-mypy_grpc="$plugin_dir/protoc-gen-mypy_grpc" \
  --python_out="$work" \
  --grpc_python_out="$work" \
  --mypy_out="$work" \
  --mypy_grpc_out="$work" \
  classroom/v1/teacher.proto

mkdir -p "$out"
for name in teacher_pb2.py teacher_pb2.pyi teacher_pb2_grpc.py teacher_pb2_grpc.pyi; do
  sed -e 's/^from classroom\.v1 import teacher_pb2/from teacher_service.api import teacher_pb2/' \
    -e 's/^import classroom\.v1\.teacher_pb2$/import teacher_service.api.teacher_pb2/' \
    -e 's/classroom\.v1\.teacher_pb2\./teacher_service.api.teacher_pb2./g' \
    "$work/classroom/v1/$name" >"$out/$name"
done
# The stubs carry "type: ignore" comments that the project's mypy settings
# (warn_unused_ignores) would report; silence that one check in generated stubs only.
for name in teacher_pb2.pyi teacher_pb2_grpc.pyi; do
  { echo '# mypy: disable-error-code="unused-ignore, overload-cannot-match"'; cat "$out/$name"; } >"$work/stub"
  mv "$work/stub" "$out/$name"
done
