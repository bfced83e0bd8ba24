// Stand-in for Unity's UnityCG.cginc with the few declarations the package's shaders use,
// so glslang can syntax- and type-check their HLSL (tests/shader/check.sh).
cbuffer UnityPerDraw { float4x4 unity_ObjectToWorld; };
cbuffer UnityPerFrame { float4x4 unity_MatrixV; float4x4 glstate_matrix_projection; };
#define UNITY_MATRIX_V unity_MatrixV
#define UNITY_MATRIX_P glstate_matrix_projection
float3 UnityObjectToViewPos(float3 pos) { return mul(UNITY_MATRIX_V, mul(unity_ObjectToWorld, float4(pos, 1.0))).xyz; }
