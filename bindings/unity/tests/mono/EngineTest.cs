// The C# bindings against the real library on 7-Scenes RedKitchen frames (Mono, no Unity):
// layouts agree with the library, a real-time loop meshes the kitchen with consistent
// events and sane vertices, the per-frame loop allocates nothing, save/load is
// bit-exact, errors arrive as OccludeException with their status, a GPU request with an
// unknown adapter falls back with a reason.
//
//   mcs -unsafe -out:target/occlude-cs-test.exe \
//       bindings/unity/com.occlude.unity/Runtime/Native/Occlude.cs bindings/unity/tests/mono/*.cs
//   LD_LIBRARY_PATH=target/release mono target/occlude-cs-test.exe ../shared/data/7scenes-redkitchen target
//
// Exits 0 when every check passes (and when the data folder is missing, saying so).
using System;
using System.Collections.Generic;
using System.Globalization;
using System.IO;
using System.Runtime.InteropServices;
using Occlude;

static class EngineTest
{
    const int W = 640, H = 480, Frames = 80;
    const int StrideSamples = W + 32; // padded rows, as XRCpuImage planes may have
    static int checks;

    static void Check(bool ok, string what)
    {
        if (!ok) throw new Exception("FAILED: " + what);
        checks++;
    }

    static double[] ReadPose(string path)
    {
        var v = new List<double>();
        foreach (var tok in File.ReadAllText(path).Split((char[])null, StringSplitOptions.RemoveEmptyEntries))
            v.Add(double.Parse(tok, CultureInfo.InvariantCulture));
        Check(v.Count == 16, "pose file has 16 numbers: " + path);
        return v.ToArray();
    }

    static int Main(string[] args)
    {
        string data = args.Length > 0 ? args[0] : "../shared/data/7scenes-redkitchen";
        string scratch = args.Length > 1 ? args[1] : Path.GetTempPath();
        if (!File.Exists(Path.Combine(data, "frame-000000.depth.png")))
        {
            Console.WriteLine("SKIP: no 7-Scenes frames in " + data);
            return 0;
        }
        try
        {
            Run(data, scratch);
        }
        catch (Exception e)
        {
            Console.Error.WriteLine(e);
            return 1;
        }
        Console.WriteLine("ok (" + checks + " checks)");
        return 0;
    }

    static void Run(string data, string scratch)
    {
        uint major, minor, patch;
        OccludeException.Check(Native.occlude_version(out major, out minor, out patch));
        Console.WriteLine("occlude " + major + "." + minor + "." + patch + ", " + Native.StatusString(Status.StructSize));
        Check(Native.StatusString(Status.Format) == "OCCLUDE_STATUS_FORMAT", "status names");

        // Layouts: the library fills struct_size with min(ours, its own), and refuses less.
        var cfg = EngineConfig.Default();
        Check(cfg.StructSize == Marshal.SizeOf(typeof(EngineConfig)), "EngineConfig size matches the library");
        Check(cfg.VoxelSizeM == 0.02f && cfg.SectorBricks == 8 && cfg.QueueLimit == 2, "config head fields");
        Check(cfg.RamBudgetBytes == 1UL << 30 && cfg.CostEwmaAlpha == 0.25 && cfg.FusionShare == 0.7, "config middle fields");
        Check(cfg.LodLeaveFactor == 0.9f && cfg.Backend == Backend.Cpu && cfg.FailOverToCpu == 1 && cfg.ForbidCpuAdapter == 0,
            "config tail fields");
        var tiny = new EngineConfig { StructSize = 8 };
        Check(Native.occlude_engine_config_default(ref tiny) == Status.StructSize, "too small a struct_size is refused");
        Check(Native.LastError().Contains("sizeof(OccludeEngineConfig)"), "with a message saying how to fix it");

        // 7-Scenes: 640x480 millimetre depth, fx = fy = 585, principal point (320, 240).
        var k = new Intrinsics(W, H, 585f, 585f, 320f, 240f);
        var depth = new ushort[Frames][];
        var poses = new double[Frames][];
        for (int f = 0; f < Frames; f++)
        {
            string stem = Path.Combine(data, string.Format("frame-{0:D6}", f));
            depth[f] = new ushort[StrideSamples * H];
            Png16.ReadInto(stem + ".depth.png", W, H, depth[f], StrideSamples);
            poses[f] = ReadPose(stem + ".pose.txt");
        }

        cfg.VoxelSizeM = 0.03f;
        cfg.SectorBricks = 4;
        using (var e = Engine.Create(cfg))
        {
            var sectors = new Dictionary<SectorKey, ulong>(); // meshed sector -> mesh version
            var lastVersion = new Dictionary<SectorKey, ulong>();
            int added = 0, updated = 0, removed = 0;
            double[] lo = { 1e9, 1e9, 1e9 }, hi = { -1e9, -1e9, -1e9 };
            for (int f = 0; f < Frames; f++)
                for (int i = 0; i < 3; i++)
                {
                    lo[i] = Math.Min(lo[i], poses[f][4 * i + 3]);
                    hi[i] = Math.Max(hi[i], poses[f][4 * i + 3]);
                }
            float reach = cfg.MaxDepthM + 2 * cfg.VoxelSizeM; // no vertex beyond depth range of some camera
            Action<EventBatch> apply = batch =>
            {
                for (int i = 0; i < batch.Count; i++)
                {
                    var ev = batch[i];
                    ulong last;
                    Check(!lastVersion.TryGetValue(ev.Key, out last) || ev.Version > last, "versions increase per sector");
                    lastVersion[ev.Key] = ev.Version;
                    bool meshed = sectors.ContainsKey(ev.Key);
                    if (ev.Kind == MeshEventKind.Removed)
                    {
                        Check(meshed && ev.Mesh.VertexCount == 0, "removed: was meshed, no mesh");
                        sectors.Remove(ev.Key);
                        removed++;
                        continue;
                    }
                    Check((ev.Kind == MeshEventKind.Added) == !meshed, "added iff not meshed");
                    if (ev.Kind == MeshEventKind.Added) added++; else updated++;
                    sectors[ev.Key] = ev.Version;
                    Check(ev.Mesh.IndexCount == 3 * (int)ev.TriangleCount && ev.Mesh.IndexCount > 0, "mesh matches its event");
                    unsafe
                    {
                        for (int j = 0; j < ev.Mesh.IndexCount; j++)
                            if (ev.Mesh.Indices[j] >= (uint)ev.Mesh.VertexCount) Check(false, "index in range");
                        for (int j = 0; j < ev.Mesh.VertexCount; j++)
                        {
                            float* p = ev.Mesh.Positions + 3 * j;
                            for (int a = 0; a < 3; a++)
                            {
                                float bmin = a == 0 ? ev.BoundsMin.X : a == 1 ? ev.BoundsMin.Y : ev.BoundsMin.Z;
                                float bmax = a == 0 ? ev.BoundsMax.X : a == 1 ? ev.BoundsMax.Y : ev.BoundsMax.Z;
                                if (!(p[a] >= bmin - cfg.VoxelSizeM && p[a] <= bmax + cfg.VoxelSizeM)) Check(false, "vertex inside its sector box");
                                if (!(p[a] >= lo[a] - reach && p[a] <= hi[a] + reach)) Check(false, "vertex within reach of the cameras");
                            }
                        }
                    }
                }
            };

            for (int f = 0; f < Frames; f++)
            {
                e.SubmitDepth(depth[f], 2 * StrideSamples, k, 0.001f, poses[f], f / 30.0);
                var r = e.Tick(15.0);
                Check(r.StructSize == Marshal.SizeOf(typeof(TickReport)), "TickReport size matches the library");
                apply(e.DrainEvents());
                if (f % 20 == 0)
                    Console.WriteLine("frame " + f + ": tick " + r.TotalMs.ToString("F1") + " ms, " + r.SectorsMeshed + " meshed, " + r.SectorsDeferred + " deferred, " + sectors.Count + " sectors with meshes");
            }
            for (int i = 0; i < 50; i++)
            {
                var r = e.Tick(double.PositiveInfinity);
                var batch = e.DrainEvents();
                apply(batch);
                if (batch.Count == 0 && r.FramesQueued == 0 && r.FrameInProgress == 0 && r.SectorsDeferred == 0) break;
            }
            SectorKey[] keys = null;
            int n = e.MeshedSectors(ref keys);
            Console.WriteLine(added + " added, " + updated + " updated, " + removed + " removed; " + n + " sectors meshed");
            Check(n == sectors.Count && n > 10, "the event stream reproduces the engine's sector set");
            for (int i = 0; i < n; i++) Check(sectors.ContainsKey(keys[i]), "meshed sector known from events");

            var merged = e.MergedMesh();
            Check(merged.IndexCount / 3 > 20000, "the kitchen has a real mesh (" + merged.IndexCount / 3 + " triangles)");
            var pos = new float[3 * merged.VertexCount];
            merged.CopyPositions(pos);
            foreach (var v in pos) if (float.IsNaN(v) || float.IsInfinity(v)) Check(false, "finite vertices");
            var mem = e.Memory();
            var tot = e.Totals();
            Check(mem.StructSize == Marshal.SizeOf(typeof(EngineMemory)) && tot.StructSize == Marshal.SizeOf(typeof(EngineTotals)), "memory / totals sizes");
            Check(tot.FramesFused + tot.FramesDropped == Frames && tot.FramesFused > 0, "every frame fused or dropped");
            Check(mem.MeshBytes > 0 && (int)mem.ResidentSectors >= n, "memory figures");
            var draw = e.DrawList(k, poses[Frames - 1]);
            Check(draw.Count > 0 && draw.Count <= n, "draw list is a culled subset");
            for (int i = 1; i < draw.Count; i++) Check(draw[i].DistanceM >= draw[i - 1].DistanceM, "draw list nearest first");

            // No per-frame garbage: a warm loop of submit / tick / drain / draw list / mesh
            // copy into reused buffers triggers no collection.
            var copy = new float[1 << 16];
            Action<int> frame = f =>
            {
                e.SubmitDepth(depth[f], 2 * StrideSamples, k, 0.001f, poses[f], 10 + f / 30.0);
                e.Tick(15.0);
                var b = e.DrainEvents();
                for (int i = 0; i < b.Count; i++)
                {
                    var m = b[i].Mesh;
                    if (3 * m.VertexCount <= copy.Length) m.CopyPositions(copy);
                }
                e.DrawList(k, poses[f]);
            };
            for (int f = 0; f < 5; f++) frame(f); // JIT warm-up
            int gen0 = GC.CollectionCount(0);
            long before = GC.GetTotalMemory(false);
            for (int f = 5; f < 45; f++) frame(f);
            long grew = GC.GetTotalMemory(false) - before;
            Console.WriteLine("per-frame loop: " + (GC.CollectionCount(0) - gen0) + " collections, heap grew " + grew + " bytes over 40 frames");
            Check(GC.CollectionCount(0) == gen0, "no garbage collection during the frame loop");
            for (int i = 0; i < 50 && (e.Tick(double.PositiveInfinity).SectorsDeferred > 0 || e.DrainEvents().Count > 0); i++) { }

            // Errors come back as exceptions with their status and the library's message.
            var bad = (double[])poses[0].Clone();
            bad[0] = 2.0;
            Status got = Status.Ok;
            try { e.SubmitDepth(depth[0], 2 * StrideSamples, k, 0.001f, bad, 0.0); }
            catch (OccludeException x) { got = x.Status; Check(x.Message.Contains("pose"), "message: " + x.Message); }
            Check(got == Status.InvalidPose, "a non-rigid pose is refused");
            got = Status.Ok;
            try { e.SubmitDepth(depth[0], 2 * W - 2, k, 0.001f, poses[0], 0.0); }
            catch (OccludeException x) { got = x.Status; }
            Check(got == Status.InvalidArgument, "a stride shorter than a row is refused");

            // Save / load: the same map bit for bit, meshed again once a camera looks.
            string path = Path.Combine(scratch, "occlude-cs-test.occmap");
            var saved = e.Save(path);
            ulong digest = e.ContentDigest();
            Check(saved.Sectors > 0 && saved.Bytes > 0, "saved");
            using (var l = Engine.Load(path))
            {
                Check(l.ContentDigest() == digest, "save/load round trip is bit-exact");
                l.SetCamera(0, k, poses[Frames - 1]);
                for (int i = 0; i < 50; i++)
                {
                    var r = l.Tick(double.PositiveInfinity);
                    if (l.DrainEvents().Count == 0 && r.Restored == 0 && r.SectorsDeferred == 0 && i > 0) break;
                }
                SectorKey[] lk = null;
                int ln = l.MeshedSectors(ref lk);
                SectorKey[] ek = null;
                int en = e.MeshedSectors(ref ek);
                Console.WriteLine("saved " + saved.Sectors + " sectors, " + saved.Bytes + " bytes; loaded engine meshes " + ln + " (original " + en + ")");
                Check(ln == en, "the loaded map meshes the same sectors");
                var cfg2 = EngineConfig.Default().WithMapFile(path);
                Check(cfg2.VoxelSizeM == 0.03f && cfg2.SectorBricks == 4, "config from the map file");
            }
            File.Delete(path);
        }

        // A GPU request that cannot be met runs on the CPU and says why.
        var gpu = EngineConfig.Default();
        gpu.Backend = Backend.Gpu;
        using (var g = Engine.Create(gpu, null, "no-such-adapter-occlude-test"))
        {
            Check(g.Backend == Backend.Cpu, "unknown adapter: CPU backend");
            var eff = g.Config();
            Check(eff.Backend == Backend.Gpu && Marshal.PtrToStringAnsi(eff.Adapter) == "no-such-adapter-occlude-test", "effective config as asked for");
            string reason = g.FallbackReason();
            Console.WriteLine("fallback reason: " + reason);
            Check(reason.Length > 0, "a fallback has a reason");
            Check(!g.InjectFault(Fault.DeviceLost), "the CPU backend has no fault hook");
        }

        // The synchronous Reconstruction through the same wrapper.
        using (var rec = new Reconstruction())
        {
            for (int f = 0; f < 10; f++)
            {
                var st = rec.IntegrateDepth(depth[f], 2 * StrideSamples, k, 0.001f, poses[f], f / 30.0);
                Check(st.Valid > 100000, "most kitchen pixels are valid");
            }
            Check(rec.UpdateMesh() > 0, "reconstruction mesh events");
            int nv, ni;
            rec.MergedMeshSize(out nv, out ni);
            var p = new float[3 * nv];
            var nrm = new float[3 * nv];
            var idx = new int[ni];
            int vw, iw;
            rec.CopyMergedMesh(p, nrm, idx, out vw, out iw);
            Check(vw == nv && iw == ni && ni > 0, "merged mesh copied");
            Status small = Status.Ok;
            try { rec.CopyMergedMesh(new float[3], null, idx, out vw, out iw); }
            catch (OccludeException x) { small = x.Status; }
            Check(small == Status.BufferSize, "too small a buffer is BUFFER_SIZE");

            // Hit tests against the kitchen's own depth: rays through a grid of pixels of the
            // last fused frame must stop where that frame measured the surface.
            const int Last = 9;
            var pose = poses[Last];
            var org = new List<float>();
            var dir = new List<float>();
            var expect = new List<double>();
            for (int v = 20; v < H; v += 40)
                for (int u = 20; u < W; u += 40)
                {
                    int mm = depth[Last][v * StrideSamples + u];
                    if (mm == 0 || mm >= 4000) continue;
                    double x = (u - 320.0) / 585.0, y = (v - 240.0) / 585.0;
                    for (int r = 0; r < 3; r++)
                    {
                        org.Add((float)pose[4 * r + 3]);
                        dir.Add((float)(pose[4 * r] * x + pose[4 * r + 1] * y + pose[4 * r + 2]));
                    }
                    expect.Add(0.001 * mm * Math.Sqrt(x * x + y * y + 1.0));
                }
            var hits = rec.Raycast(org.ToArray(), dir.ToArray(), 8f);
            var err = new List<double>();
            int facing = 0;
            var above = new List<float>();
            var below = new List<float>();
            for (int i = 0; i < hits.Length; i++)
            {
                if (hits[i].Hit == 0) continue;
                err.Add(Math.Abs(hits[i].DistanceM - expect[i]));
                var hn = hits[i].Normal;
                if (hn.X * dir[3 * i] + hn.Y * dir[3 * i + 1] + hn.Z * dir[3 * i + 2] < 0) facing++;
                var hp = hits[i].Position;
                above.AddRange(new[] { hp.X + 0.01f * hn.X, hp.Y + 0.01f * hn.Y, hp.Z + 0.01f * hn.Z });
                below.AddRange(new[] { hp.X - 0.01f * hn.X, hp.Y - 0.01f * hn.Y, hp.Z - 0.01f * hn.Z });
            }
            err.Sort();
            double medianErr = err.Count > 0 ? err[err.Count / 2] : double.NaN;
            Console.WriteLine("hit tests: " + err.Count + " of " + hits.Length + " rays hit, median |hit - measured depth| = "
                + (1000 * medianErr).ToString("F1") + " mm");
            // Misses are pixels on depth edges and near the border that few frames saw.
            Check(hits.Length > 150 && err.Count >= 0.8 * hits.Length, "rays through measured pixels hit the map");
            Check(medianErr < 0.01, "hits lie on the measured surface (median within half a voxel)");
            Check(facing >= 0.9 * err.Count, "hit normals face the camera");
            var da = rec.Distance(above.ToArray());
            var db = rec.Distance(below.ToArray());
            int goodAbove = 0, goodBelow = 0;
            for (int i = 0; i < da.Length; i++)
            {
                if (da[i].Known == 1 && da[i].DistanceM > 0f && da[i].DistanceM < 0.02f) goodAbove++;
                if (db[i].Known == 1 && db[i].DistanceM < 0f && db[i].DistanceM > -0.02f) goodBelow++;
            }
            Console.WriteLine("distances 1 cm off the hits: " + goodAbove + " / " + goodBelow + " of " + da.Length
                + " in front / behind as expected (first: " + da[0].Known + " " + da[0].DistanceM + ", " + db[0].Known + " " + db[0].DistanceM + ")");
            // Thin structures and edges (the band is projective) account for the rest.
            Check(goodAbove >= 0.8 * da.Length && goodBelow >= 0.8 * db.Length,
                "1 cm off the surface along the normal: distance about +1 cm in front, -1 cm behind");
            Status badRay = Status.Ok;
            try { rec.Raycast(new float[6], new float[] { 0, 0, 1, 0, 0, 0 }); }
            catch (OccludeException x) { badRay = x.Status; }
            Check(badRay == Status.InvalidArgument, "a zero direction is refused");

            // Level of detail around the last camera: coarser far away, never empty.
            int lv, li;
            rec.BuildLodMesh(new Vec3f { X = (float)pose[3], Y = (float)pose[7], Z = (float)pose[11] }, 0.8f, 1.6f, out lv, out li);
            var lp = new float[3 * lv];
            var lidx = new int[li];
            rec.CopyLodMesh(lp, null, lidx, out vw, out iw);
            Check(li > 0 && li < ni && iw == li, "the LoD mesh is smaller than the full mesh (" + li / 3 + " of " + ni / 3 + " triangles)");

            // Save and load: the loaded map meshes to the same mesh.
            var mapPath = Path.Combine(scratch, "csharp-reconstruction.occl");
            rec.Save(mapPath);
            using (var loaded = Reconstruction.Load(mapPath))
            {
                Check(loaded.UpdateMesh() > 0, "the loaded map meshes");
                int lnv, lni;
                loaded.MergedMeshSize(out lnv, out lni);
                Check(lnv == nv && lni == ni, "the loaded map gives the same mesh");
                var hits2 = loaded.Raycast(org.ToArray(), dir.ToArray(), 8f);
                bool same = true;
                for (int i = 0; i < hits.Length; i++) same &= hits2[i].Hit == hits[i].Hit && hits2[i].DistanceM == hits[i].DistanceM;
                Check(same, "the loaded map answers hit tests identically");
            }
        }
    }
}
