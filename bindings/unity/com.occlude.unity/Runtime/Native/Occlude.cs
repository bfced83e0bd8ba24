// C# bindings for the Occlude C ABI (bindings/c/include/occlude.h): P/Invoke declarations,
// struct mirrors (same field order and types as the header, LayoutKind.Sequential), and
// owning wrappers over SafeHandles: Engine (the real-time engine) and Reconstruction.
//
// This file uses no Unity type: CI compiles it with Mono's mcs and runs a test program
// against the real library (bindings/unity/tests/mono). The Unity package's other
// scripts build on it.
//
// Garbage: per-frame calls (SubmitDepth*, Tick, DrainEvents, DrawList, mesh copies) do not
// allocate; results are structs, arrays are the caller's and reused. Strings (errors,
// fallback reason, paths) allocate, but only on failure or rare calls.
//
// Lifetimes: an EventBatch (DrainEvents), a DrawList and a MeshView point into memory the
// engine owns, valid until the same call is made again on that engine or it is disposed.
// Copy what you keep (MeshView.Copy*).
//
// Threading: an Engine may be called from any thread (the native handle is locked);
// a Reconstruction from one thread at a time.
using System;
using System.Runtime.InteropServices;
using System.Text;

namespace Occlude
{
    /// <summary>Result of every native call (OccludeStatus). Codes are only appended.</summary>
    public enum Status : int
    {
        Ok = 0, InvalidArgument = 1, InvalidPose = 2, InvalidIntrinsics = 3, BufferSize = 4,
        NoValidDepth = 5, InvalidConfig = 6, InvalidPointCloud = 7, Io = 8, Panic = 9,
        StructSize = 10, Format = 11, Backend = 12,
    }

    public enum MeshEventKind : int { Added = 0, Updated = 1, Removed = 2 }

    public enum Backend : int { Cpu = 0, Gpu = 1 }

    public enum BackPressure : uint { CoalescePerCamera = 0, DropOldest = 1 }

    public enum Fault : uint { DeviceLost = 0, OutOfMemory = 1 }

    [StructLayout(LayoutKind.Sequential)]
    public struct Intrinsics
    {
        public uint Width, Height;
        public float Fx, Fy, Cx, Cy;
        public Intrinsics(uint width, uint height, float fx, float fy, float cx, float cy)
        {
            Width = width; Height = height; Fx = fx; Fy = fy; Cx = cx; Cy = cy;
        }
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct SectorKey : IEquatable<SectorKey>
    {
        public int X, Y, Z;
        public SectorKey(int x, int y, int z) { X = x; Y = y; Z = z; }
        public bool Equals(SectorKey o) { return X == o.X && Y == o.Y && Z == o.Z; }
        public override bool Equals(object o) { return o is SectorKey && Equals((SectorKey)o); }
        public override int GetHashCode() { return (X * 73856093) ^ (Y * 19349663) ^ (Z * 83492791); }
        public override string ToString() { return "(" + X + ", " + Y + ", " + Z + ")"; }
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct Vec3f { public float X, Y, Z; }

    [StructLayout(LayoutKind.Sequential)]
    public struct Timing { public double P50Ms, P95Ms, P99Ms, MaxMs; public ulong Count; }

    /// <summary>A mesh owned by the library (see the lifetime rule in the file header):
    /// 3 floats per vertex for positions and normals, 3 indices per triangle.</summary>
    [StructLayout(LayoutKind.Sequential)]
    public unsafe struct MeshView
    {
        public float* Positions;
        public float* Normals;
        public uint* Indices;
        public UIntPtr VertexCountRaw;
        public UIntPtr IndexCountRaw;

        public int VertexCount { get { return checked((int)VertexCountRaw.ToUInt64()); } }
        public int IndexCount { get { return checked((int)IndexCountRaw.ToUInt64()); } }

        /// <summary>Copy 3 * VertexCount position floats into dst (reused by the caller).</summary>
        public void CopyPositions(float[] dst) { CopyFloats(Positions, 3 * VertexCount, dst); }
        public void CopyNormals(float[] dst) { CopyFloats(Normals, 3 * VertexCount, dst); }
        public void CopyIndices(int[] dst)
        {
            int n = IndexCount;
            if (dst == null || dst.Length < n) throw new ArgumentException("index buffer holds fewer than " + n);
            if (n > 0) Marshal.Copy((IntPtr)Indices, dst, 0, n);
        }

        static void CopyFloats(float* src, int n, float[] dst)
        {
            if (dst == null || dst.Length < n) throw new ArgumentException("float buffer holds fewer than " + n);
            if (n > 0) Marshal.Copy((IntPtr)src, dst, 0, n);
        }
    }

    /// <summary>OccludeEngineConfig. Get one from EngineConfig.Default() and change fields.
    /// Booleans are uint (0/1). StorePath / Adapter are set through Engine.Create's string
    /// arguments.</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct EngineConfig
    {
        public uint StructSize;
        public float VoxelSizeM;
        public int SectorBricks;
        public float TruncationVoxels, MaxWeight, MinWeightForMesh, MaxDepthM, MinDepthM;
        public uint DepthWeighting, AllocationStridePx;
        public float CarveWeight;
        public uint Dynamic;
        public BackPressure BackPressure;
        public uint QueueLimit;
        public float ActiveRangeM, RangeHysteresisM, NearRangeM;
        public uint MaxResidencyMovesPerTick;
        public ulong RamBudgetBytes, GpuBudgetBytes, RamCacheBytes;
        public IntPtr StorePath;
        public double CostEwmaAlpha, InitialMeshMsPerBrick, BudgetMargin, FusionShare;
        public uint CostModelLearning, SliceFusion, FailOverToCpu, Lod;
        public float LodNearM, LodFarM, LodLeaveFactor;
        public Backend Backend;
        public IntPtr Adapter;
        public uint ForbidCpuAdapter;

        /// <summary>The library's defaults (EngineConfig::default(), CPU backend).</summary>
        public static EngineConfig Default()
        {
            var c = new EngineConfig { StructSize = (uint)Marshal.SizeOf(typeof(EngineConfig)) };
            OccludeException.Check(Native.occlude_engine_config_default(ref c));
            return c;
        }

        /// <summary>These settings with the map and fusion settings a map file was saved with.</summary>
        public EngineConfig WithMapFile(string path)
        {
            var c = this;
            c.StructSize = (uint)Marshal.SizeOf(typeof(EngineConfig));
            OccludeException.Check(Native.occlude_engine_config_from_map_file(Native.Utf8(path), ref c));
            return c;
        }
    }

    /// <summary>OccludeConfig (the synchronous Reconstruction's map and fusion settings).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct Config
    {
        public uint StructSize;
        public float VoxelSizeM;
        public int SectorBricks;
        public float TruncationVoxels, MaxWeight, MinWeightForMesh, MaxDepthM, MinDepthM;
        public uint DepthWeighting, AllocationStridePx;
        public float CarveWeight;

        public static Config Default()
        {
            var c = new Config { StructSize = (uint)Marshal.SizeOf(typeof(Config)) };
            OccludeException.Check(Native.occlude_config_default(ref c));
            return c;
        }
    }

    /// <summary>One hit test's result (OccludeRayHit).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct RayHit
    {
        /// <summary>1 when the ray met a surface within range (the other fields are 0 otherwise).</summary>
        public uint Hit;
        /// <summary>Distance from the origin along the normalised direction, metres.</summary>
        public float DistanceM;
        public Vec3f Position, Normal;
        public SectorKey Sector;
    }

    /// <summary>One signed-distance result (OccludeDistance).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct DistanceResult
    {
        /// <summary>1 when the point lies in observed space within the truncation band.</summary>
        public uint Known;
        /// <summary>Signed distance to the surface, metres: positive in free space.</summary>
        public float DistanceM;
        public Vec3f Gradient;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct IntegrateStats
    {
        public ulong Valid, Invalid, BricksAllocated, BricksVisited, BricksChanged;
        public double AllocateMs, IntegrateMs;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct LodStats { public ulong Sectors, Triangles; public double MeshMs; public ulong Meshed, TrianglesMeshed; }

    /// <summary>OccludeTickReport: what one Tick did.</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct TickReport
    {
        public uint StructSize, FrameInProgress;
        public ulong Tick;
        public double BudgetMs, TotalMs, FuseMs, MeshMs, ResidencyMs, PredictedMeshMs, MeshMsPerBrick;
        public ulong FramesFused, FramesDropped, FramesQueued, FramesFailed, BricksFused, SectorsLost;
        public ulong SectorsMeshed, BricksMeshed, TrianglesMeshed, SectorsDeferred, SectorsSkipped;
        public ulong Evicted, EvictedForBudget, Restored, Spilled, Events, ErrorCount;
        public uint FailedOver, OverRamBudget, OverGpuBudget, Reserved;
        public LodStats Lod0, Lod1, Lod2;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct EngineMemory
    {
        public uint StructSize, Reserved;
        public ulong BackendHostBytes, LiveVoxelBytes, DeviceBytes, MeshBytes, ColdRamBytes, DiskBytes;
        public ulong StorePendingBytes, QueueBytes, AccountedRamBytes, ResidentSectors, RamTierSectors, DiskTierSectors;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct EngineTotals
    {
        public uint StructSize, Reserved;
        public ulong FramesFused, FramesDropped, FramesRejected, Evicted, Restored, RestoredVerified;
        public ulong Spilled, SectorsMeshed, FailOvers, SectorsLost;
    }

    /// <summary>OccludeEngineEvent: one sector mesh change. Mesh is empty for Removed.</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct EngineEvent
    {
        public MeshEventKind Kind;
        public SectorKey Key;
        public uint Lod, Evicted;
        public ulong Version, MapVersion, TriangleCount;
        public Vec3f BoundsMin, BoundsMax;
        public MeshView Mesh;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct DrawItem
    {
        public SectorKey Key;
        public uint Lod;
        public ulong Version;
        public float DistanceM;
        public uint Reserved;
        public MeshView Mesh;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct SaveReport { public ulong Sectors, Bytes; }

    /// <summary>Events of one DrainEvents, read in place; valid until the next DrainEvents.</summary>
    public unsafe struct EventBatch
    {
        readonly EngineEvent* items;
        public readonly int Count;
        internal EventBatch(EngineEvent* p, int n) { items = p; Count = n; }
        public EngineEvent this[int i]
        {
            get
            {
                if ((uint)i >= (uint)Count) throw new IndexOutOfRangeException();
                return items[i];
            }
        }
    }

    /// <summary>Items of one DrawList, read in place; valid until the next DrawList.</summary>
    public unsafe struct DrawList
    {
        readonly DrawItem* items;
        public readonly int Count;
        internal DrawList(DrawItem* p, int n) { items = p; Count = n; }
        public DrawItem this[int i]
        {
            get
            {
                if ((uint)i >= (uint)Count) throw new IndexOutOfRangeException();
                return items[i];
            }
        }
    }

    /// <summary>A native call failed: Status is the category, Message the library's text.</summary>
    public class OccludeException : Exception
    {
        public readonly Status Status;
        public OccludeException(Status status, string message) : base(status + ": " + message) { Status = status; }
        public static void Check(Status s)
        {
            if (s != Status.Ok) throw new OccludeException(s, Native.LastError());
        }
    }

    /// <summary>Owns an OccludeEngine*; destroys it once, even when the wrapper is not disposed.</summary>
    public sealed class EngineHandle : SafeHandle
    {
        public EngineHandle() : base(IntPtr.Zero, true) { }
        public override bool IsInvalid { get { return handle == IntPtr.Zero; } }
        protected override bool ReleaseHandle() { return Native.occlude_engine_destroy(handle) == Status.Ok; }
    }

    /// <summary>Owns an OccludeReconstruction*.</summary>
    public sealed class ReconstructionHandle : SafeHandle
    {
        public ReconstructionHandle() : base(IntPtr.Zero, true) { }
        public override bool IsInvalid { get { return handle == IntPtr.Zero; } }
        protected override bool ReleaseHandle() { return Native.occlude_destroy(handle) == Status.Ok; }
    }

    /// <summary>Raw entry points of occlude.h (size_t is UIntPtr, strings are UTF-8 byte arrays).</summary>
    public static unsafe class Native
    {
#if UNITY_IOS && !UNITY_EDITOR
        public const string Lib = "__Internal"; // iOS links libocclude.a into the app
#else
        public const string Lib = "occlude";
#endif
        const CallingConvention CC = CallingConvention.Cdecl;

        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_last_error(byte* buffer, UIntPtr capacity, out UIntPtr length);
        [DllImport(Lib, CallingConvention = CC)] public static extern IntPtr occlude_status_string(int status);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_version(out uint major, out uint minor, out uint patch);

        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_config_default(ref EngineConfig config);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_config_from_map_file(byte[] path, ref EngineConfig config);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_create(ref EngineConfig config, out EngineHandle engine);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_load(byte[] path, ref EngineConfig config, out EngineHandle engine);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_load(byte[] path, IntPtr nullConfig, out EngineHandle engine);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_destroy(IntPtr engine);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_submit_depth_u16(EngineHandle e, void* depth, UIntPtr depthBytes, UIntPtr rowStrideBytes, ref Intrinsics k, float depthScaleM, double* worldFromCamera, double timestampS, uint cameraId);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_submit_depth_f32(EngineHandle e, void* depth, UIntPtr depthBytes, UIntPtr rowStrideBytes, ref Intrinsics k, double* worldFromCamera, double timestampS, uint cameraId);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_submit_points(EngineHandle e, float* xyz, UIntPtr pointCount, float* origin, double timestampS, uint cameraId);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_set_camera(EngineHandle e, uint cameraId, ref Intrinsics k, double* worldFromCamera, float farM);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_remove_camera(EngineHandle e, uint cameraId);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_tick(EngineHandle e, double budgetMs, ref TickReport report);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_tick_errors(EngineHandle e, byte* buffer, UIntPtr capacity, out UIntPtr length);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_drain_events(EngineHandle e, out EngineEvent* events, out UIntPtr count);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_draw_list(EngineHandle e, ref Intrinsics k, double* worldFromCamera, float farM, out DrawItem* items, out UIntPtr count);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_merged_mesh(EngineHandle e, out MeshView mesh);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_sector_mesh(EngineHandle e, SectorKey key, out MeshView mesh);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_meshed_sectors(EngineHandle e, SectorKey* keys, UIntPtr capacity, out UIntPtr count);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_cold_sectors(EngineHandle e, SectorKey* keys, UIntPtr capacity, out UIntPtr count);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_export(EngineHandle e, byte[] path);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_save(EngineHandle e, byte[] path, out SaveReport report);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_memory(EngineHandle e, ref EngineMemory memory);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_totals(EngineHandle e, ref EngineTotals totals);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_tick_timing(EngineHandle e, out Timing timing);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_counters(EngineHandle e, out ulong ticks, out UIntPtr queued);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_content_digest(EngineHandle e, out ulong digest);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_config(EngineHandle e, ref EngineConfig config);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_backend(EngineHandle e, out Backend backend);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_fallback_reason(EngineHandle e, byte* buffer, UIntPtr capacity, out UIntPtr length);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_engine_inject_fault(EngineHandle e, Fault fault, out uint injected);

        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_config_default(ref Config config);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_create(ref Config config, out ReconstructionHandle recon);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_destroy(IntPtr recon);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_integrate_depth_u16(ReconstructionHandle r, void* depth, UIntPtr depthBytes, UIntPtr rowStrideBytes, ref Intrinsics k, float depthScaleM, double* worldFromCamera, double timestampS, uint cameraId, out IntegrateStats stats);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_integrate_depth_f32(ReconstructionHandle r, void* depth, UIntPtr depthBytes, UIntPtr rowStrideBytes, ref Intrinsics k, double* worldFromCamera, double timestampS, uint cameraId, out IntegrateStats stats);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_update_mesh(ReconstructionHandle r, out UIntPtr eventCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_merged_mesh_size(ReconstructionHandle r, out UIntPtr vertexCount, out UIntPtr indexCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_copy_merged_mesh(ReconstructionHandle r, float* positions, float* normals, UIntPtr vertexCapacity, uint* indices, UIntPtr indexCapacity, out UIntPtr verticesWritten, out UIntPtr indicesWritten);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_save_mesh(ReconstructionHandle r, byte[] path);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_save(ReconstructionHandle r, byte[] path);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_load(byte[] path, out ReconstructionHandle recon);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_raycast(ReconstructionHandle r, float* origins, float* directions, UIntPtr count, float maxDistanceM, float minWeight, RayHit* hits);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_distance(ReconstructionHandle r, float* pointsXyz, UIntPtr count, float minWeight, DistanceResult* results);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_build_lod_mesh(ReconstructionHandle r, float* viewpoint, float distance1M, float distance2M, out UIntPtr vertexCount, out UIntPtr indexCount);
        [DllImport(Lib, CallingConvention = CC)] public static extern Status occlude_copy_lod_mesh(ReconstructionHandle r, float* positions, float* normals, UIntPtr vertexCapacity, uint* indices, UIntPtr indexCapacity, out UIntPtr verticesWritten, out UIntPtr indicesWritten);

        /// <summary>NUL-terminated UTF-8 bytes of a string (for paths).</summary>
        public static byte[] Utf8(string s)
        {
            if (s == null) throw new ArgumentNullException("s");
            var n = Encoding.UTF8.GetByteCount(s);
            var b = new byte[n + 1];
            Encoding.UTF8.GetBytes(s, 0, s.Length, b, 0);
            return b;
        }

        internal delegate Status TextCall(byte* buffer, UIntPtr capacity, out UIntPtr length);

        /// <summary>Read a string through a (buffer, capacity, &amp;length) call: size, then copy.</summary>
        internal static string Text(TextCall call)
        {
            UIntPtr len;
            var s = call(null, UIntPtr.Zero, out len);
            if (s != Status.Ok && s != Status.BufferSize) throw new OccludeException(s, LastError());
            int n = (int)len.ToUInt64();
            if (n == 0) return "";
            var buf = new byte[n + 1];
            fixed (byte* p = buf)
            {
                OccludeException.Check(call(p, (UIntPtr)buf.Length, out len));
            }
            return Encoding.UTF8.GetString(buf, 0, n);
        }

        /// <summary>This thread's last error message.</summary>
        public static string LastError()
        {
            try { return Text(occlude_last_error); }
            catch (OccludeException) { return "(the error message could not be read)"; }
        }

        /// <summary>The name of a status code ("OCCLUDE_STATUS_IO").</summary>
        public static string StatusString(Status s) { return Marshal.PtrToStringAnsi(occlude_status_string((int)s)); }
    }

    /// <summary>The real-time engine: submit depth from any number of cameras, Tick(budget)
    /// once per frame, consume mesh events. Dispose it (or let the SafeHandle finalize).</summary>
    public sealed unsafe class Engine : IDisposable
    {
        readonly EngineHandle h;
        static readonly uint TickReportSize = (uint)Marshal.SizeOf(typeof(TickReport));

        Engine(EngineHandle handle) { h = handle; }

        /// <summary>An engine with the default configuration (CPU backend).</summary>
        public static Engine Create() { return Create(EngineConfig.Default()); }

        /// <summary>An engine from a configuration; storePath (disk tier file) and adapter
        /// (GPU adapter substring) may be null.</summary>
        public static Engine Create(EngineConfig config, string storePath = null, string adapter = null)
        {
            return WithStrings(config, storePath, adapter, (ref EngineConfig c) =>
            {
                EngineHandle e;
                OccludeException.Check(Native.occlude_engine_create(ref c, out e));
                return e;
            });
        }

        /// <summary>Load a map file written by Save. config null: the defaults with the file's
        /// map settings (otherwise pass config.WithMapFile(path)).</summary>
        public static Engine Load(string path, EngineConfig? config = null, string storePath = null, string adapter = null)
        {
            var p = Native.Utf8(path);
            if (config == null)
            {
                EngineHandle e;
                OccludeException.Check(Native.occlude_engine_load(p, IntPtr.Zero, out e));
                return new Engine(e);
            }
            return WithStrings(config.Value, storePath, adapter, (ref EngineConfig c) =>
            {
                EngineHandle e;
                OccludeException.Check(Native.occlude_engine_load(p, ref c, out e));
                return e;
            });
        }

        delegate EngineHandle Build(ref EngineConfig c);

        static Engine WithStrings(EngineConfig c, string storePath, string adapter, Build build)
        {
            c.StructSize = (uint)Marshal.SizeOf(typeof(EngineConfig));
            var store = storePath == null ? null : Native.Utf8(storePath);
            var adap = adapter == null ? null : Native.Utf8(adapter);
            fixed (byte* s = store)
            fixed (byte* a = adap)
            {
                c.StorePath = (IntPtr)s; // copied by the library during the call
                c.Adapter = (IntPtr)a;
                return new Engine(build(ref c));
            }
        }

        public void Dispose() { h.Dispose(); }

        static void CheckPose(double[] pose)
        {
            if (pose == null || pose.Length != 16) throw new ArgumentException("worldFromCamera must hold 16 doubles (row-major 4x4)");
        }

        /// <summary>Queue a uint16 depth image (metres = value * depthScaleM; rows
        /// rowStrideBytes apart, 0 = packed). depthBytes: readable bytes at depth.</summary>
        public void SubmitDepthU16(IntPtr depth, long depthBytes, int rowStrideBytes, Intrinsics k, float depthScaleM,
            double[] worldFromCamera, double timestampS, uint cameraId = 0)
        {
            CheckPose(worldFromCamera);
            fixed (double* pose = worldFromCamera)
            {
                OccludeException.Check(Native.occlude_engine_submit_depth_u16(h, (void*)depth, (UIntPtr)(ulong)depthBytes,
                    (UIntPtr)(uint)rowStrideBytes, ref k, depthScaleM, pose, timestampS, cameraId));
            }
        }

        /// <summary>Queue a float depth image in metres (0 / NaN = invalid).</summary>
        public void SubmitDepthF32(IntPtr depth, long depthBytes, int rowStrideBytes, Intrinsics k,
            double[] worldFromCamera, double timestampS, uint cameraId = 0)
        {
            CheckPose(worldFromCamera);
            fixed (double* pose = worldFromCamera)
            {
                OccludeException.Check(Native.occlude_engine_submit_depth_f32(h, (void*)depth, (UIntPtr)(ulong)depthBytes,
                    (UIntPtr)(uint)rowStrideBytes, ref k, pose, timestampS, cameraId));
            }
        }

        public void SubmitDepth(ushort[] depth, int rowStrideBytes, Intrinsics k, float depthScaleM,
            double[] worldFromCamera, double timestampS, uint cameraId = 0)
        {
            if (depth == null) throw new ArgumentNullException("depth");
            fixed (ushort* p = depth)
            {
                SubmitDepthU16((IntPtr)p, 2L * depth.Length, rowStrideBytes, k, depthScaleM, worldFromCamera, timestampS, cameraId);
            }
        }

        public void SubmitDepth(float[] depth, int rowStrideBytes, Intrinsics k, double[] worldFromCamera,
            double timestampS, uint cameraId = 0)
        {
            if (depth == null) throw new ArgumentNullException("depth");
            fixed (float* p = depth)
            {
                SubmitDepthF32((IntPtr)p, 4L * depth.Length, rowStrideBytes, k, worldFromCamera, timestampS, cameraId);
            }
        }

        /// <summary>Queue pointCount world points (xyz: 3 floats each) seen from origin.</summary>
        public void SubmitPoints(float[] xyz, int pointCount, float originX, float originY, float originZ,
            double timestampS, uint cameraId = 0)
        {
            if (xyz == null || xyz.Length < 3 * pointCount || pointCount < 0) throw new ArgumentException("xyz holds fewer than 3 * pointCount floats");
            float* o = stackalloc float[3];
            o[0] = originX; o[1] = originY; o[2] = originZ;
            fixed (float* p = xyz)
            {
                OccludeException.Check(Native.occlude_engine_submit_points(h, p, (UIntPtr)(uint)pointCount, o, timestampS, cameraId));
            }
        }

        /// <summary>Register or move a camera that does not submit frames (farM 0 = fusion range).</summary>
        public void SetCamera(uint cameraId, Intrinsics k, double[] worldFromCamera, float farM = 0f)
        {
            CheckPose(worldFromCamera);
            fixed (double* pose = worldFromCamera)
            {
                OccludeException.Check(Native.occlude_engine_set_camera(h, cameraId, ref k, pose, farM));
            }
        }

        public void RemoveCamera(uint cameraId) { OccludeException.Check(Native.occlude_engine_remove_camera(h, cameraId)); }

        /// <summary>One frame of work under budgetMs (double.PositiveInfinity: all of it).</summary>
        public TickReport Tick(double budgetMs)
        {
            var report = new TickReport { StructSize = TickReportSize }; // on the stack: no garbage, no sharing between threads
            OccludeException.Check(Native.occlude_engine_tick(h, budgetMs, ref report));
            return report;
        }

        /// <summary>The last tick's error texts, one per line.</summary>
        public string TickErrors()
        {
            return Native.Text((byte* b, UIntPtr c, out UIntPtr l) => Native.occlude_engine_tick_errors(h, b, c, out l));
        }

        /// <summary>Mesh events since the last drain, oldest first, read in place.</summary>
        public EventBatch DrainEvents()
        {
            EngineEvent* p;
            UIntPtr n;
            OccludeException.Check(Native.occlude_engine_drain_events(h, out p, out n));
            return new EventBatch(p, checked((int)n.ToUInt64()));
        }

        /// <summary>Visible sector meshes from a view, nearest first, read in place.</summary>
        public DrawList DrawList(Intrinsics k, double[] worldFromCamera, float farM = 0f)
        {
            CheckPose(worldFromCamera);
            DrawItem* p;
            UIntPtr n;
            fixed (double* pose = worldFromCamera)
            {
                OccludeException.Check(Native.occlude_engine_draw_list(h, ref k, pose, farM, out p, out n));
            }
            return new DrawList(p, checked((int)n.ToUInt64()));
        }

        /// <summary>Every sector mesh merged (valid until the next MergedMesh).</summary>
        public MeshView MergedMesh()
        {
            MeshView m;
            OccludeException.Check(Native.occlude_engine_merged_mesh(h, out m));
            return m;
        }

        /// <summary>One sector's mesh, empty when it has none (valid until the next SectorMesh).</summary>
        public MeshView SectorMesh(SectorKey key)
        {
            MeshView m;
            OccludeException.Check(Native.occlude_engine_sector_mesh(h, key, out m));
            return m;
        }

        delegate Status KeysCall(SectorKey* keys, UIntPtr capacity, out UIntPtr count);

        static int Keys(KeysCall call, ref SectorKey[] buffer)
        {
            UIntPtr n;
            for (;;)
            {
                if (buffer == null) buffer = new SectorKey[16];
                Status s;
                fixed (SectorKey* p = buffer)
                {
                    s = call(p, (UIntPtr)(uint)buffer.Length, out n);
                }
                if (s == Status.Ok) return (int)n.ToUInt64();
                if (s != Status.BufferSize) throw new OccludeException(s, Native.LastError());
                buffer = new SectorKey[(int)n.ToUInt64() * 2];
            }
        }

        /// <summary>Sorted keys of the meshed sectors into buffer (grown when too small); returns the count.</summary>
        public int MeshedSectors(ref SectorKey[] buffer)
        {
            return Keys((SectorKey* k, UIntPtr c, out UIntPtr n) => Native.occlude_engine_meshed_sectors(h, k, c, out n), ref buffer);
        }

        /// <summary>Sorted keys of the evicted (RAM tier / disk) sectors.</summary>
        public int ColdSectors(ref SectorKey[] buffer)
        {
            return Keys((SectorKey* k, UIntPtr c, out UIntPtr n) => Native.occlude_engine_cold_sectors(h, k, c, out n), ref buffer);
        }

        public void Export(string path) { OccludeException.Check(Native.occlude_engine_export(h, Native.Utf8(path))); }

        public SaveReport Save(string path)
        {
            SaveReport r;
            OccludeException.Check(Native.occlude_engine_save(h, Native.Utf8(path), out r));
            return r;
        }

        public EngineMemory Memory()
        {
            var m = new EngineMemory { StructSize = (uint)Marshal.SizeOf(typeof(EngineMemory)) };
            OccludeException.Check(Native.occlude_engine_memory(h, ref m));
            return m;
        }

        public EngineTotals Totals()
        {
            var t = new EngineTotals { StructSize = (uint)Marshal.SizeOf(typeof(EngineTotals)) };
            OccludeException.Check(Native.occlude_engine_totals(h, ref t));
            return t;
        }

        public Timing TickTiming()
        {
            Timing t;
            OccludeException.Check(Native.occlude_engine_tick_timing(h, out t));
            return t;
        }

        public ulong Ticks
        {
            get
            {
                ulong t; UIntPtr q;
                OccludeException.Check(Native.occlude_engine_counters(h, out t, out q));
                return t;
            }
        }

        public int Queued
        {
            get
            {
                ulong t; UIntPtr q;
                OccludeException.Check(Native.occlude_engine_counters(h, out t, out q));
                return (int)q.ToUInt64();
            }
        }

        /// <summary>Equal digests mean bit-identical maps.</summary>
        public ulong ContentDigest()
        {
            ulong d;
            OccludeException.Check(Native.occlude_engine_content_digest(h, out d));
            return d;
        }

        /// <summary>The effective configuration (Backend / Adapter as asked for; the
        /// StorePath / Adapter pointers stay valid while the engine lives).</summary>
        public EngineConfig Config()
        {
            var c = new EngineConfig { StructSize = (uint)Marshal.SizeOf(typeof(EngineConfig)) };
            OccludeException.Check(Native.occlude_engine_config(h, ref c));
            return c;
        }

        /// <summary>The backend that runs now.</summary>
        public Backend Backend
        {
            get
            {
                Backend b;
                OccludeException.Check(Native.occlude_engine_backend(h, out b));
                return b;
            }
        }

        /// <summary>Why a GPU request runs on the CPU ("" when it does not).</summary>
        public string FallbackReason()
        {
            return Native.Text((byte* b, UIntPtr c, out UIntPtr l) => Native.occlude_engine_fallback_reason(h, b, c, out l));
        }

        /// <summary>Testing hook: simulate a device fault; false where the backend has none (CPU).</summary>
        public bool InjectFault(Fault fault)
        {
            uint ok;
            OccludeException.Check(Native.occlude_engine_inject_fault(h, fault, out ok));
            return ok != 0;
        }
    }

    /// <summary>The synchronous pipeline: fuse a frame now, re-mesh on demand, copy the
    /// merged mesh into caller buffers. One thread at a time.</summary>
    public sealed unsafe class Reconstruction : IDisposable
    {
        readonly ReconstructionHandle h;

        public Reconstruction() : this(Config.Default()) { }

        public Reconstruction(Config config)
        {
            config.StructSize = (uint)Marshal.SizeOf(typeof(Config));
            OccludeException.Check(Native.occlude_create(ref config, out h));
        }

        Reconstruction(ReconstructionHandle handle) { h = handle; }

        /// <summary>Load a map file written by Save (or by Engine.Save); configuration from the file.</summary>
        public static Reconstruction Load(string path)
        {
            ReconstructionHandle r;
            OccludeException.Check(Native.occlude_load(Native.Utf8(path), out r));
            return new Reconstruction(r);
        }

        /// <summary>Save the map atomically, in the format Engine.Load reads too.</summary>
        public void Save(string path) { OccludeException.Check(Native.occlude_save(h, Native.Utf8(path))); }

        /// <summary>Hit tests: origins and directions hold 3 floats per ray (directions of any
        /// non-zero length); one RayHit per ray, in order. Only voxels fused with at least
        /// minWeight count; maxDistanceM may be float.PositiveInfinity. A bad ray throws
        /// (InvalidArgument, naming its index) and writes nothing.</summary>
        public RayHit[] Raycast(float[] origins, float[] directions, float maxDistanceM = float.PositiveInfinity, float minWeight = 1f)
        {
            if (origins == null || directions == null) throw new ArgumentNullException(origins == null ? "origins" : "directions");
            if (origins.Length % 3 != 0 || origins.Length != directions.Length)
                throw new ArgumentException("origins and directions must hold 3 floats per ray, as many of each");
            int n = origins.Length / 3;
            var hits = new RayHit[n];
            fixed (float* o = origins)
            fixed (float* d = directions)
            fixed (RayHit* out_ = hits)
            {
                OccludeException.Check(Native.occlude_raycast(h, o, d, (UIntPtr)(uint)n, maxDistanceM, minWeight, out_));
            }
            return hits;
        }

        /// <summary>Signed distances at points (3 floats each) inside the truncation band;
        /// Known = 0 where a point is not in observed space within the band.</summary>
        public DistanceResult[] Distance(float[] pointsXyz, float minWeight = 1f)
        {
            if (pointsXyz == null) throw new ArgumentNullException("pointsXyz");
            if (pointsXyz.Length % 3 != 0) throw new ArgumentException("pointsXyz must hold 3 floats per point");
            int n = pointsXyz.Length / 3;
            var res = new DistanceResult[n];
            fixed (float* p = pointsXyz)
            fixed (DistanceResult* out_ = res)
            {
                OccludeException.Check(Native.occlude_distance(h, p, (UIntPtr)(uint)n, minWeight, out_));
            }
            return res;
        }

        /// <summary>Mesh with distance LoD around a viewpoint (level 1 beyond distance1M,
        /// level 2 beyond distance2M); copy it with CopyLodMesh.</summary>
        public void BuildLodMesh(Vec3f viewpoint, float distance1M, float distance2M, out int vertices, out int indices)
        {
            UIntPtr v, i;
            float* vp = stackalloc float[3];
            vp[0] = viewpoint.X; vp[1] = viewpoint.Y; vp[2] = viewpoint.Z;
            OccludeException.Check(Native.occlude_build_lod_mesh(h, vp, distance1M, distance2M, out v, out i));
            vertices = (int)v.ToUInt64();
            indices = (int)i.ToUInt64();
        }

        /// <summary>Copy the mesh of the last BuildLodMesh (as CopyMergedMesh).</summary>
        public void CopyLodMesh(float[] positions, float[] normals, int[] indices, out int vertices, out int indexCount)
        {
            CopyMesh(Native.occlude_copy_lod_mesh, positions, normals, indices, out vertices, out indexCount);
        }

        public void Dispose() { h.Dispose(); }

        /// <summary>Fuse a uint16 depth image now (rows rowStrideBytes apart, 0 = packed).</summary>
        public IntegrateStats IntegrateDepth(ushort[] depth, int rowStrideBytes, Intrinsics k, float depthScaleM,
            double[] worldFromCamera, double timestampS, uint cameraId = 0)
        {
            if (depth == null) throw new ArgumentNullException("depth");
            if (worldFromCamera == null || worldFromCamera.Length != 16) throw new ArgumentException("worldFromCamera must hold 16 doubles");
            IntegrateStats st;
            fixed (ushort* p = depth)
            fixed (double* pose = worldFromCamera)
            {
                OccludeException.Check(Native.occlude_integrate_depth_u16(h, p, (UIntPtr)(2UL * (ulong)depth.Length),
                    (UIntPtr)(uint)rowStrideBytes, ref k, depthScaleM, pose, timestampS, cameraId, out st));
            }
            return st;
        }

        /// <summary>Re-mesh dirty sectors; returns the number of mesh events.</summary>
        public int UpdateMesh()
        {
            UIntPtr n;
            OccludeException.Check(Native.occlude_update_mesh(h, out n));
            return (int)n.ToUInt64();
        }

        /// <summary>Vertex and index counts of the merged (welded) mesh.</summary>
        public void MergedMeshSize(out int vertices, out int indices)
        {
            UIntPtr v, i;
            OccludeException.Check(Native.occlude_merged_mesh_size(h, out v, out i));
            vertices = (int)v.ToUInt64();
            indices = (int)i.ToUInt64();
        }

        /// <summary>Copy the merged mesh (positions / normals: 3 floats per vertex; normals may be null).</summary>
        public void CopyMergedMesh(float[] positions, float[] normals, int[] indices, out int vertices, out int indexCount)
        {
            CopyMesh(Native.occlude_copy_merged_mesh, positions, normals, indices, out vertices, out indexCount);
        }

        delegate Status CopyCall(ReconstructionHandle r, float* positions, float* normals, UIntPtr vertexCapacity,
            uint* indices, UIntPtr indexCapacity, out UIntPtr verticesWritten, out UIntPtr indicesWritten);

        /// <summary>The two-call copy shared by the merged and the LoD mesh.</summary>
        void CopyMesh(CopyCall call, float[] positions, float[] normals, int[] indices, out int vertices, out int indexCount)
        {
            if (positions == null || indices == null) throw new ArgumentNullException(positions == null ? "positions" : "indices");
            if (normals != null && normals.Length < positions.Length) throw new ArgumentException("normals shorter than positions");
            UIntPtr vw, iw;
            fixed (float* p = positions)
            fixed (float* n = normals)
            fixed (int* i = indices)
            {
                OccludeException.Check(call(h, p, n, (UIntPtr)(uint)(positions.Length / 3),
                    (uint*)i, (UIntPtr)(uint)indices.Length, out vw, out iw));
            }
            vertices = (int)vw.ToUInt64();
            indexCount = (int)iw.ToUInt64();
        }

        public void SaveMesh(string path) { OccludeException.Check(Native.occlude_save_mesh(h, Native.Utf8(path))); }
    }
}
