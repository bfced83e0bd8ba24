// Minimal stand-ins for the ARFoundation / ARSubsystems / Unity.Collections types
// OccludeARFoundationFeed uses (signatures as in ARFoundation 5). Tests hand the managers
// the image and intrinsics a device would produce.
using System;
using System.Runtime.InteropServices;

namespace Unity.Collections
{
    /// <summary>A byte buffer pinned for its pointer, as a NativeArray&lt;byte&gt; would be.</summary>
    public struct NativeArray<T> : IDisposable where T : struct
    {
        internal GCHandle pin;
        internal T[] items;
        public NativeArray(T[] source)
        {
            items = source;
            pin = GCHandle.Alloc(source, GCHandleType.Pinned);
        }
        public int Length { get { return items == null ? 0 : items.Length; } }
        public void Dispose() { if (pin.IsAllocated) pin.Free(); }
    }
}

namespace Unity.Collections.LowLevel.Unsafe
{
    public static class NativeArrayUnsafeUtility
    {
        public static unsafe void* GetUnsafeReadOnlyPtr<T>(NativeArray<T> a) where T : struct
        {
            return (void*)a.pin.AddrOfPinnedObject();
        }
    }
}

namespace UnityEngine.XR.ARSubsystems
{
    public struct XRCameraIntrinsics
    {
        public Vector2 focalLength;
        public Vector2 principalPoint;
        public Vector2Int resolution;
    }

    public struct XRCpuImage : IDisposable
    {
        public enum Format { Unknown = 0, AndroidYuv420_888 = 1, IosYpCbCr420_8BiPlanarFullRange = 2, OneComponent8 = 3, DepthFloat32 = 4, DepthUint16 = 5 }

        public struct Plane
        {
            public int rowStride;
            public int pixelStride;
            public Unity.Collections.NativeArray<byte> data;
        }

        public int width;
        public int height;
        public Format format;
        public double timestamp;
        internal Plane plane0;
        internal Action disposed;

        public Plane GetPlane(int index)
        {
            if (index != 0) throw new ArgumentOutOfRangeException("index");
            return plane0;
        }

        public void Dispose() { if (disposed != null) disposed(); }

        /// <summary>Test helper: an image over `bytes` (rows rowStride bytes apart).</summary>
        public static XRCpuImage ForTests(int width, int height, Format format, int rowStride, int pixelStride, byte[] bytes, double timestamp, Action disposed)
        {
            var p = new Plane { rowStride = rowStride, pixelStride = pixelStride, data = new Unity.Collections.NativeArray<byte>(bytes) };
            return new XRCpuImage { width = width, height = height, format = format, timestamp = timestamp, plane0 = p, disposed = () => { p.data.Dispose(); disposed(); } };
        }
    }
}

namespace UnityEngine.XR.ARFoundation
{
    public class AROcclusionManager : MonoBehaviour
    {
        /// <summary>Test hook: the next image to hand out (taken once).</summary>
        public UnityEngine.XR.ARSubsystems.XRCpuImage? next;

        public bool TryAcquireEnvironmentDepthCpuImage(out UnityEngine.XR.ARSubsystems.XRCpuImage image)
        {
            image = next.GetValueOrDefault();
            bool ok = next.HasValue;
            next = null;
            return ok;
        }
    }

    public class ARCameraManager : MonoBehaviour
    {
        /// <summary>Test hook: the intrinsics to report (null: none yet).</summary>
        public UnityEngine.XR.ARSubsystems.XRCameraIntrinsics? intrinsics;

        public bool TryGetIntrinsics(out UnityEngine.XR.ARSubsystems.XRCameraIntrinsics i)
        {
            i = intrinsics.GetValueOrDefault();
            return intrinsics.HasValue;
        }
    }
}
