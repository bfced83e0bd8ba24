// Occlude C ABI for Unity (P/Invoke). Put the native library where Unity finds plugins
// (Assets/Plugins/<platform>/: libocclude.so, occlude.dll, libocclude.dylib; on iOS link
// libocclude.a and change Lib to "__Internal"). Documented in bindings/c/README.md.
//
// Frames: Occlude uses OpenCV's camera frame (x right, y DOWN, z forward) and right-handed
// worlds; Unity is left-handed with y UP. With S = diag(1, -1, 1) (flip y), the Occlude
// world is Unity's world seen through S:
//   world_from_camera = S * cameraLocalToWorld * S        (Pose.FromUnity)
//   Unity vertex / normal = S * Occlude vertex / normal    (negate y)
//   Unity triangle = (i0, i2, i1) for Occlude (i0, i1, i2) (S is a reflection: swap winding)
using System;
using System.Runtime.InteropServices;
using UnityEngine;
using UnityEngine.Rendering;

namespace Occlude
{
    /// <summary>Result of every native call (OccludeStatus in occlude.h).</summary>
    public enum Status : int
    {
        Ok = 0, InvalidArgument = 1, InvalidPose = 2, InvalidIntrinsics = 3, BufferSize = 4,
        NoValidDepth = 5, InvalidConfig = 6, InvalidPointCloud = 7, Io = 8, Panic = 9,
    }

    public enum MeshEventKind : int { Added = 0, Updated = 1, Removed = 2 }

    [StructLayout(LayoutKind.Sequential)]
    public struct Config
    {
        public float voxelSizeM; public int sectorBricks; public float truncationVoxels; public float maxWeight;
        public float minWeightForMesh; public float maxDepthM; public float minDepthM; public uint depthWeighting;
        public uint allocationStridePx; public float carveWeight;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct Intrinsics { public uint width, height; public float fx, fy, cx, cy; }

    [StructLayout(LayoutKind.Sequential)]
    public struct IntegrateStats
    {
        public ulong valid, invalid, bricksAllocated, bricksVisited, bricksChanged;
        public double allocateMs, integrateMs;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct SectorKey { public int x, y, z; }

    [StructLayout(LayoutKind.Sequential)]
    public struct MeshEvent
    {
        public SectorKey key; public MeshEventKind kind; public uint triangleCount; public uint vertexCount;
        public ulong version;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct Memory { public ulong voxelsBytes, liveVoxelsBytes, meshBytes, overheadBytes, bricks, sectors; }

    /// <summary>Raw entry points, one per function in occlude.h (size_t is UIntPtr).</summary>
    public static class Native
    {
        const string Lib = "occlude";
        const CallingConvention CC = CallingConvention.Cdecl;

        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_last_error(byte[] buffer, UIntPtr capacity, out UIntPtr length);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_config_default(out Config config);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_create(ref Config config, out IntPtr handle);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_destroy(IntPtr handle);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_integrate_depth_u16(IntPtr handle, IntPtr depth, UIntPtr depthLen, ref Intrinsics k, float depthScaleM, double[] worldFromCamera, double timestampS, uint cameraId, out IntegrateStats stats);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_integrate_depth_f32(IntPtr handle, IntPtr depth, UIntPtr depthLen, ref Intrinsics k, double[] worldFromCamera, double timestampS, uint cameraId, out IntegrateStats stats);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_integrate_points(IntPtr handle, float[] xyz, UIntPtr pointCount, float[] origin, double timestampS, out IntegrateStats stats);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_update_mesh(IntPtr handle, out UIntPtr eventCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_mesh_events(IntPtr handle, [Out] MeshEvent[] events, UIntPtr capacity, out UIntPtr written);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_sector_mesh_size(IntPtr handle, SectorKey key, out UIntPtr vertexCount, out UIntPtr indexCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_copy_sector_mesh(IntPtr handle, SectorKey key, [Out] float[] positions, [Out] float[] normals, UIntPtr vertexCapacity, [Out] uint[] indices, UIntPtr indexCapacity, out UIntPtr verticesWritten, out UIntPtr indicesWritten);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_merged_mesh_size(IntPtr handle, out UIntPtr vertexCount, out UIntPtr indexCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_copy_merged_mesh(IntPtr handle, [Out] float[] positions, [Out] float[] normals, UIntPtr vertexCapacity, [Out] uint[] indices, UIntPtr indexCapacity, out UIntPtr verticesWritten, out UIntPtr indicesWritten);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_save_mesh(IntPtr handle, [MarshalAs(UnmanagedType.LPUTF8Str)] string path);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_memory(IntPtr handle, out Memory memory);

        /// <summary>This thread's last error message.</summary>
        public static string LastError()
        {
            occlude_last_error(null, UIntPtr.Zero, out UIntPtr len);
            var buf = new byte[(int)len + 1];
            occlude_last_error(buf, (UIntPtr)buf.Length, out len);
            return System.Text.Encoding.UTF8.GetString(buf, 0, (int)len);
        }
    }

    /// <summary>A native call failed; Status says which category, Message is the Rust error text.</summary>
    public class OccludeException : Exception
    {
        public readonly Status Status;
        public OccludeException(Status status, string message) : base($"{status}: {message}") { Status = status; }
        internal static void Check(Status s) { if (s != Status.Ok) throw new OccludeException(s, Native.LastError()); }
    }

    /// <summary>Conversions between Unity's frame and Occlude's (see the file header).</summary>
    public static class Frames
    {
        /// <summary>world_from_camera (row-major, 16 doubles) from a Unity camera's localToWorld
        /// (use a unit-scale TRS: Matrix4x4.TRS(cam.position, cam.rotation, Vector3.one)).
        /// Element (i, j) of S*M*S is M[i, j] negated when exactly one of i, j is 1 (the y row/column).</summary>
        public static double[] PoseFromUnity(Matrix4x4 cameraLocalToWorld, double[] into = null)
        {
            var r = into ?? new double[16];
            for (int i = 0; i < 4; i++)
                for (int j = 0; j < 4; j++)
                    r[i * 4 + j] = ((i == 1) ^ (j == 1) ? -1.0 : 1.0) * cameraLocalToWorld[i, j];
            return r;
        }

        /// <summary>An Occlude world point (or normal) in Unity world coordinates.</summary>
        public static Vector3 ToUnity(float x, float y, float z) => new Vector3(x, -y, z);

        /// <summary>Fill a Unity mesh from Occlude buffers: y negated, winding swapped.</summary>
        public static void ToUnityMesh(float[] pos, float[] nrm, int vertexCount, uint[] idx, int indexCount, Mesh mesh)
        {
            var v = new Vector3[vertexCount];
            var n = new Vector3[vertexCount];
            for (int i = 0; i < vertexCount; i++)
            {
                v[i] = ToUnity(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]);
                n[i] = ToUnity(nrm[3 * i], nrm[3 * i + 1], nrm[3 * i + 2]);
            }
            var t = new int[indexCount];
            for (int i = 0; i + 2 < indexCount; i += 3)
            {
                t[i] = (int)idx[i]; t[i + 1] = (int)idx[i + 2]; t[i + 2] = (int)idx[i + 1];
            }
            mesh.Clear();
            mesh.indexFormat = vertexCount > 65535 ? IndexFormat.UInt32 : IndexFormat.UInt16;
            mesh.vertices = v;
            mesh.normals = n;
            mesh.triangles = t;
            mesh.RecalculateBounds();
        }
    }

    /// <summary>Owning wrapper over an OccludeReconstruction handle. Use from one thread at a time.</summary>
    public sealed class Reconstruction : IDisposable
    {
        IntPtr handle;
        readonly double[] pose = new double[16];
        MeshEvent[] events = new MeshEvent[64];
        float[] pos = new float[0], nrm = new float[0];
        uint[] idx = new uint[0];

        public Reconstruction(float voxelSizeM = 0.02f)
        {
            OccludeException.Check(Native.occlude_config_default(out Config c));
            c.voxelSizeM = voxelSizeM;
            OccludeException.Check(Native.occlude_create(ref c, out handle));
        }

        /// <summary>Fuse a uint16 depth image (row 0 = top of the image) given a Unity camera pose.
        /// depth points at width*height samples, e.g. NativeArray's GetUnsafeReadOnlyPtr or XRCpuImage plane data.</summary>
        public IntegrateStats IntegrateDepthU16(IntPtr depth, Intrinsics k, float depthScaleM, Matrix4x4 unityCameraToWorld, double timeS)
        {
            Frames.PoseFromUnity(unityCameraToWorld, pose);
            OccludeException.Check(Native.occlude_integrate_depth_u16(handle, depth, (UIntPtr)(k.width * k.height), ref k, depthScaleM, pose, timeS, 0, out IntegrateStats s));
            return s;
        }

        /// <summary>Fuse a float depth image in metres (row 0 = top).</summary>
        public IntegrateStats IntegrateDepthF32(IntPtr depth, Intrinsics k, Matrix4x4 unityCameraToWorld, double timeS)
        {
            Frames.PoseFromUnity(unityCameraToWorld, pose);
            OccludeException.Check(Native.occlude_integrate_depth_f32(handle, depth, (UIntPtr)(k.width * k.height), ref k, pose, timeS, 0, out IntegrateStats s));
            return s;
        }

        /// <summary>Re-mesh dirty sectors; returns this update's events (valid until the next call).</summary>
        public ArraySegment<MeshEvent> UpdateMesh()
        {
            OccludeException.Check(Native.occlude_update_mesh(handle, out UIntPtr n));
            if ((int)n > events.Length) events = new MeshEvent[(int)n];
            OccludeException.Check(Native.occlude_mesh_events(handle, events, (UIntPtr)events.Length, out UIntPtr w));
            return new ArraySegment<MeshEvent>(events, 0, (int)w);
        }

        /// <summary>Copy one sector's mesh into a Unity mesh (Unity frame). False when it has none.</summary>
        public bool SectorMesh(SectorKey key, Mesh into)
        {
            OccludeException.Check(Native.occlude_sector_mesh_size(handle, key, out UIntPtr nv, out UIntPtr ni));
            if ((ulong)ni == 0) return false;
            if (pos.Length < 3 * (int)nv) { pos = new float[3 * (int)nv]; nrm = new float[3 * (int)nv]; }
            if (idx.Length < (int)ni) idx = new uint[(int)ni];
            OccludeException.Check(Native.occlude_copy_sector_mesh(handle, key, pos, nrm, (UIntPtr)(pos.Length / 3), idx, (UIntPtr)idx.Length, out UIntPtr vw, out UIntPtr iw));
            Frames.ToUnityMesh(pos, nrm, (int)vw, idx, (int)iw, into);
            return true;
        }

        public void SaveMesh(string path) => OccludeException.Check(Native.occlude_save_mesh(handle, path));

        public void Dispose()
        {
            if (handle != IntPtr.Zero) { Native.occlude_destroy(handle); handle = IntPtr.Zero; }
            GC.SuppressFinalize(this);
        }

        ~Reconstruction() { if (handle != IntPtr.Zero) Native.occlude_destroy(handle); }
    }
}
