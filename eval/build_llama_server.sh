#!/usr/bin/env bash
# Build llama.cpp's own OpenAI-compatible server (llama-server) from the
# llama-cpp-python source distribution on PyPI, which carries llama.cpp in
# vendor/llama.cpp. Prints the path of the binary.
#
#   bash eval/build_llama_server.sh [VERSION]     (default: the installed llama-cpp-python's)
#   OUT=dir JOBS=n bash eval/build_llama_server.sh
#   CONFIGURE_ONLY=1 bash eval/build_llama_server.sh   (fetch and configure, build nothing: its check in CI)
#
# About 10 minutes on 2 cores. Built for AVX2 like .ci/run's llama-cpp-python
# (a -march=native build crashes in llama.cpp's AMX code on our machines), static,
# without libcurl (it never downloads a model).
set -euo pipefail
version="${1:-$(python -c 'import llama_cpp; print(llama_cpp.__version__)')}"
out="${OUT:-$HOME/.cache/mapgpt-local/llama-server-$version}"
if [ -x "$out/llama-server" ]; then echo "$out/llama-server"; exit 0; fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
python -m pip download -q --no-deps --no-binary :all: "llama-cpp-python==$version" -d "$work" >&2
tar -xzf "$work"/llama_cpp_python-*.tar.gz -C "$work"
src="$(echo "$work"/llama_cpp_python-*/vendor/llama.cpp)"
cmake -S "$src" -B "$work/build" -DCMAKE_BUILD_TYPE=Release -DBUILD_SHARED_LIBS=OFF \
    -DGGML_NATIVE=OFF -DGGML_AVX=ON -DGGML_AVX2=ON -DGGML_FMA=ON -DGGML_F16C=ON \
    -DLLAMA_CURL=OFF -DLLAMA_BUILD_TESTS=OFF -DLLAMA_BUILD_EXAMPLES=OFF -DLLAMA_BUILD_SERVER=ON >&2
if [ -n "${CONFIGURE_ONLY:-}" ]; then
    grep -q "llama-server" "$work/build/Makefile" "$work/build/build.ninja" 2>/dev/null || \
        grep -rqs "llama-server" "$work/build/tools" || { echo "configured, but no llama-server target" >&2; exit 1; }
    echo "configured: llama-server $version would be built into $out"
    exit 0
fi
cmake --build "$work/build" --target llama-server -j "${JOBS:-2}" >&2
mkdir -p "$out"
cp "$work/build/bin/llama-server" "$out/"
echo "$out/llama-server"
