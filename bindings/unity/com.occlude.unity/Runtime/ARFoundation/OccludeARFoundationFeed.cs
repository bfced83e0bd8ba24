// Feeds ARFoundation's environment depth (AROcclusionManager's CPU image: ARKit scene
// depth, float metres; ARCore depth, uint16 millimetres) and the AR camera's pose into
// the engine of an OccludeSectorMeshes, once per frame. Its own assembly
// (Occlude.ARFoundation) is only compiled when the project has com.unity.xr.arfoundation
// >= 4.1 (versionDefines sets OCCLUDE_ARFOUNDATION, defineConstraints requires it).
#if OCCLUDE_ARFOUNDATION
using System;
using Unity.Collections.LowLevel.Unsafe;
using UnityEngine;
using UnityEngine.XR.ARFoundation;
using UnityEngine.XR.ARSubsystems;

namespace Occlude
{
    public sealed class OccludeARFoundationFeed : MonoBehaviour
    {
        public AROcclusionManager occlusionManager;
        public ARCameraManager cameraManager;
        public OccludeSectorMeshes target;
        [Tooltip("Camera id in the engine (several feeds can share one engine).")] public uint cameraId;

        readonly double[] pose = new double[16];
        /// <summary>Frames handed to the engine so far.</summary>
        public int FramesSubmitted { get; private set; }
        /// <summary>Why the last frame was skipped ("" when it was not).</summary>
        public string LastSkip { get; private set; }

        void Update()
        {
            var engine = target != null ? target.Engine : null;
            if (engine == null || occlusionManager == null || cameraManager == null) return;
            XRCameraIntrinsics ci;
            if (!cameraManager.TryGetIntrinsics(out ci)) { LastSkip = "no camera intrinsics"; return; }
            XRCpuImage image;
            if (!occlusionManager.TryAcquireEnvironmentDepthCpuImage(out image)) { LastSkip = "no depth image"; return; }
            using (image)
            {
                var plane = image.GetPlane(0);
                bool f32 = image.format == XRCpuImage.Format.DepthFloat32;
                bool u16 = image.format == XRCpuImage.Format.DepthUint16;
                if (!(f32 || u16) || plane.pixelStride != (f32 ? 4 : 2)) { LastSkip = "unsupported depth format " + image.format; return; }
                // The intrinsics are those of the colour image; the depth image covers the
                // same field of view at its own resolution.
                float sx = (float)image.width / ci.resolution.x, sy = (float)image.height / ci.resolution.y;
                var k = new Intrinsics((uint)image.width, (uint)image.height, ci.focalLength.x * sx, ci.focalLength.y * sy,
                    (ci.principalPoint.x + 0.5f) * sx - 0.5f, (ci.principalPoint.y + 0.5f) * sy - 0.5f);
                // The CPU image is in the sensor's orientation; the camera transform follows
                // the screen.
                var cam = cameraManager.transform;
                var m = Matrix4x4.TRS(cam.position, cam.rotation, Vector3.one) * OccludeFrames.SensorFromDisplay(Screen.orientation);
                OccludeFrames.PoseFromUnity(m, pose);
                unsafe
                {
                    var data = (IntPtr)NativeArrayUnsafeUtility.GetUnsafeReadOnlyPtr(plane.data);
                    if (f32) engine.SubmitDepthF32(data, plane.data.Length, plane.rowStride, k, pose, image.timestamp, cameraId);
                    else engine.SubmitDepthU16(data, plane.data.Length, plane.rowStride, k, 0.001f, pose, image.timestamp, cameraId);
                }
                FramesSubmitted++;
                LastSkip = "";
            }
        }
    }
}
#endif
