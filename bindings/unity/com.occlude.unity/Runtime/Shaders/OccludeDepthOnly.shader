// Occlusion for AR: draws the reconstructed sector meshes into the depth buffer only
// (no colour), before the opaque geometry, so virtual objects behind real surfaces are
// hidden while the camera image shows through. Faces seen from free space are front
// faces (OccludeFrames swaps the winding), so the default Cull Back applies.
Shader "Occlude/DepthOnly"
{
    Properties
    {
        [Tooltip(Metres the surface is pushed away from the camera, against z-fighting at contact)]
        _DepthBias ("Depth bias (m)", Float) = 0.005
    }
    SubShader
    {
        Tags { "Queue" = "Geometry-10" "RenderType" = "Opaque" "IgnoreProjector" = "True" }
        Pass
        {
            Name "DepthOnly"
            ZWrite On
            ZTest LEqual
            ColorMask 0
            Cull Back

            HLSLPROGRAM
            #pragma vertex vert
            #pragma fragment frag
            #include "UnityCG.cginc"

            float _DepthBias;

            struct Attributes { float4 positionOS : POSITION; };
            struct Varyings { float4 positionCS : SV_POSITION; };

            Varyings vert(Attributes v)
            {
                Varyings o;
                // Push the vertex along the view ray, away from the camera.
                float3 viewPos = UnityObjectToViewPos(v.positionOS.xyz);
                viewPos *= 1.0 + _DepthBias / max(length(viewPos), 1e-4);
                o.positionCS = mul(UNITY_MATRIX_P, float4(viewPos, 1.0));
                return o;
            }

            half4 frag(Varyings i) : SV_Target { return 0; }
            ENDHLSL
        }
    }
    Fallback Off
}
