#!/usr/bin/env bash
# Everything of the C# bindings and the Unity package that runs without Unity, against
# the native library in $1 (default target/release), from the repository root:
#   1. the wrapper (Runtime/Native/Occlude.cs) and its test on 7-Scenes frames (Mono);
#   2. the package's runtime scripts against stub Unity / ARFoundation types, with and
#      without ARFoundation, and their test (feed -> engine -> per-sector meshes);
#   3. the shaders' HLSL with glslang, the package's JSON files.
# Needs mcs and mono (Debian: mono-mcs mono-runtime) and glslangValidator (glslang-tools).
set -euo pipefail
lib="$(cd "${1:-target/release}" && pwd)"
out="${2:-target}"
pkg=bindings/unity/com.occlude.unity/Runtime
tests=bindings/unity/tests
runtime=$(find "$pkg" -name '*.cs' | sort)
mcs -unsafe -warnaserror -out:"$out/occlude-cs-test.exe" "$pkg/Native/Occlude.cs" "$tests"/mono/*.cs
LD_LIBRARY_PATH="$lib" mono "$out/occlude-cs-test.exe" ../shared/data/7scenes-redkitchen "$out"
# shellcheck disable=SC2086 # file lists
mcs -unsafe -warnaserror -target:library -out:"$out/occlude-unity-noar.dll" $runtime "$tests/stubs/UnityEngineStubs.cs"
# shellcheck disable=SC2086
mcs -unsafe -warnaserror -define:OCCLUDE_ARFOUNDATION -out:"$out/occlude-unity-test.exe" $runtime "$tests"/stubs/*.cs "$tests"/unity/*.cs
LD_LIBRARY_PATH="$lib" mono "$out/occlude-unity-test.exe"
bash "$tests/shader/check.sh"
# Unity reads these as JSON: a syntax error would only show in the editor.
for f in bindings/unity/com.occlude.unity/package.json $(find "$pkg" -name '*.asmdef'); do
  python3 -m json.tool "$f" >/dev/null || { echo "$f is not valid JSON"; exit 1; }
done
echo "package.json and assembly definitions parse"
