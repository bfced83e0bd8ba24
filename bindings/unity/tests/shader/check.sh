#!/usr/bin/env bash
# Syntax- and type-check the HLSL of the package's shaders with glslang (HLSL front end),
# against a stand-in UnityCG.cginc. ShaderLab itself (Properties, Pass state) is not
# checked: only Unity parses it.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
command -v glslangValidator >/dev/null || { echo "glslangValidator not found (apt-get install glslang-tools)"; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp "$here/UnityCG.cginc" "$tmp/"
for shader in "$here"/../../com.occlude.unity/Runtime/Shaders/*.shader; do
  # The program between HLSLPROGRAM and ENDHLSL; #pragma lines are Unity's.
  sed -n '/HLSLPROGRAM/,/ENDHLSL/p' "$shader" | sed '1d;$d' | grep -v '^\s*#pragma' > "$tmp/program.hlsl"
  props=$(sed -n 's/^\s*\(_[A-Za-z0-9]*\) *(.*/\1/p' "$shader")
  for p in $props; do grep -q "$p" "$tmp/program.hlsl" || { echo "$shader: property $p unused by the program"; exit 1; }; done
  for stage in vert:vert frag:frag; do
    glslangValidator -D -V -S "${stage%%:*}" -e "${stage##*:}" -I"$tmp" -o "$tmp/out.spv" "$tmp/program.hlsl" >"$tmp/log" ||
      { cat "$tmp/log"; echo "$shader: ${stage%%:*} stage does not compile"; exit 1; }
  done
  echo "$(basename "$shader"): vertex and fragment programs compile"
done
