// The Unity package's runtime scripts on stubbed Unity / ARFoundation types (Mono, no
// Unity), against the real library: the ARFoundation feed hands a tilted camera's depth
// images (float metres and uint16 millimetres, padded rows, intrinsics of a larger colour
// image) to the engine; OccludeSectorMeshes turns the events into per-sector meshes that
// must lie on the scene's wall in Unity coordinates, face the camera, keep Unity's
// winding, disappear when the camera leaves and come back when it returns.
//
//   mcs -unsafe -define:OCCLUDE_ARFOUNDATION -out:target/occlude-unity-test.exe \
//       $(find bindings/unity/com.occlude.unity/Runtime -name '*.cs') \
//       bindings/unity/tests/stubs/*.cs bindings/unity/tests/unity/*.cs
//   LD_LIBRARY_PATH=target/release mono target/occlude-unity-test.exe
using System;
using System.Reflection;
using Occlude;
using UnityEngine;
using UnityEngine.XR.ARFoundation;
using UnityEngine.XR.ARSubsystems;

static class PackageTest
{
    const float WallZ = 1.5f; // Unity world plane z = 1.5 m
    const int DW = 160, DH = 120, PadBytes = 64;
    static int checks;

    static void Check(bool ok, string what)
    {
        if (!ok) throw new Exception("FAILED: " + what);
        checks++;
    }

    static void Call(object o, string method)
    {
        var m = o.GetType().GetMethod(method, BindingFlags.Instance | BindingFlags.NonPublic | BindingFlags.Public);
        m.Invoke(o, null);
    }

    static int Main()
    {
        try
        {
            PoseMapsPointsLikeUnity();
            FeedAndSectorMeshes();
        }
        catch (Exception e)
        {
            Console.Error.WriteLine(e is TargetInvocationException ? e.InnerException : e);
            return 1;
        }
        Console.WriteLine("ok (" + checks + " checks)");
        return 0;
    }

    /// <summary>A point seen by a Unity camera lands where Occlude's pose puts it (y flipped).</summary>
    static void PoseMapsPointsLikeUnity()
    {
        var m = Matrix4x4.TRS(new Vector3(0.3f, 1.2f, -0.4f), Quaternion.Euler(15f, 30f, 5f), Vector3.one);
        var pose = new double[16];
        OccludeFrames.PoseFromUnity(m, pose);
        var local = new Vector3(0.2f, -0.1f, 2f);     // Unity camera space (y up)
        var world = m.MultiplyPoint(local);          // Unity world
        double[] cv = { local.x, -local.y, local.z }; // the same point in OpenCV camera space
        for (int i = 0; i < 3; i++)
        {
            double w = pose[4 * i] * cv[0] + pose[4 * i + 1] * cv[1] + pose[4 * i + 2] * cv[2] + pose[4 * i + 3];
            double expect = i == 1 ? -world.y : i == 0 ? world.x : world.z;
            Check(Math.Abs(w - expect) < 1e-5, "pose maps camera points to the flipped Unity world");
        }
    }

    static Vector3 Rotate(Quaternion q, Vector3 v) { return Matrix4x4.TRS(Vector3.zero, q, Vector3.one).MultiplyPoint(v); }

    /// <summary>Depth of the wall for the depth image's own intrinsics, rows padded.</summary>
    static byte[] WallDepth(Transform cam, float fx, float fy, float cx, float cy, bool millimetres, out int rowStride)
    {
        int px = millimetres ? 2 : 4;
        rowStride = DW * px + PadBytes;
        var bytes = new byte[rowStride * DH];
        for (int i = 0; i < bytes.Length; i++) bytes[i] = 0xff; // padding: garbage
        for (int v = 0; v < DH; v++)
            for (int u = 0; u < DW; u++)
            {
                // OpenCV ray (z = 1) -> Unity camera space (y up) -> world.
                var dir = Rotate(cam.rotation, new Vector3((u - cx) / fx, -(v - cy) / fy, 1f));
                float z = (WallZ - cam.position.z) / dir.z; // z-depth, since the ray has camera z = 1
                byte[] b = millimetres ? BitConverter.GetBytes((ushort)Math.Round(z * 1000f)) : BitConverter.GetBytes(z);
                Buffer.BlockCopy(b, 0, bytes, v * rowStride + u * px, px);
            }
        return bytes;
    }

    static void FeedAndSectorMeshes()
    {
        var root = new GameObject("Occlude");
        var meshes = root.AddComponent<OccludeSectorMeshes>();
        meshes.voxelSize = 0.04f;
        meshes.sectorBricks = 2;
        meshes.maxDepth = 3f;
        meshes.tickBudgetMs = 1000f;
        Call(meshes, "OnEnable");
        Check(meshes.Engine != null, "engine created on enable");

        var camGo = new GameObject("AR Camera");
        var cameraManager = camGo.AddComponent<ARCameraManager>();
        var occlusion = camGo.AddComponent<AROcclusionManager>();
        var feed = root.AddComponent<OccludeARFoundationFeed>();
        feed.target = meshes;
        feed.cameraManager = cameraManager;
        feed.occlusionManager = occlusion;
        camGo.transform.position = new Vector3(0.1f, 1.2f, 0f);
        camGo.transform.rotation = Quaternion.Euler(10f, 15f, 0f);
        Screen.orientation = ScreenOrientation.LandscapeLeft;

        // Colour image 320x240; the depth image covers it at half resolution.
        var ci = new XRCameraIntrinsics { focalLength = new Vector2(250f, 250f), principalPoint = new Vector2(159.5f, 119.5f), resolution = new Vector2Int(320, 240) };
        cameraManager.intrinsics = ci;
        float fx = 125f, cx = (159.5f + 0.5f) / 2f - 0.5f, cy = (119.5f + 0.5f) / 2f - 0.5f;
        Call(feed, "Update");
        Check(feed.LastSkip == "no depth image" && feed.FramesSubmitted == 0, "no image: skipped");

        int disposed = 0;
        for (int f = 0; f < 4; f++)
        {
            bool mm = f % 2 == 1; // ARCore-style uint16 millimetres every other frame
            int stride;
            var bytes = WallDepth(camGo.transform, fx, fx, cx, cy, mm, out stride);
            occlusion.next = XRCpuImage.ForTests(DW, DH, mm ? XRCpuImage.Format.DepthUint16 : XRCpuImage.Format.DepthFloat32,
                stride, mm ? 2 : 4, bytes, f / 30.0, () => disposed++);
            Call(feed, "Update");
            Call(meshes, "LateUpdate");
        }
        Check(feed.FramesSubmitted == 4 && disposed == 4, "every image submitted and released");
        occlusion.next = XRCpuImage.ForTests(DW, DH, XRCpuImage.Format.DepthFloat32, DW * 4, 2, new byte[DW * DH * 4], 1.0, () => disposed++);
        Call(feed, "Update");
        Check(feed.FramesSubmitted == 4 && feed.LastSkip.StartsWith("unsupported") && disposed == 5, "bad pixel stride skipped, image released");
        Call(meshes, "LateUpdate");

        SectorKey[] keys = null;
        int n = meshes.Engine.MeshedSectors(ref keys);
        Console.WriteLine(n + " sectors meshed, " + meshes.SectorCount + " sector objects");
        Check(n > 4 && meshes.SectorCount == n, "one object per meshed sector");
        int tris = 0;
        for (int i = 0; i < n; i++)
        {
            var obj = meshes.SectorObject(keys[i]);
            Check(obj != null && obj.gameObject.activeSelf && obj.transform.parent == root.transform, "sector object under the component");
            var mesh = obj.sharedMesh;
            var v = mesh.vertices;
            var nrm = mesh.normals;
            var t = mesh.triangles;
            Check(v.Length > 0 && nrm.Length == v.Length && t.Length % 3 == 0, "mesh filled");
            foreach (var p in v) Check(Math.Abs(p.z - WallZ) < meshes.voxelSize, "vertex on the wall in Unity coordinates: " + p);
            foreach (var q in nrm) Check(q.z < -0.9f, "normal faces the camera (-z): " + q);
            for (int j = 0; j < t.Length; j += 3)
            {
                var c = Vector3.Cross(v[t[j + 1]] - v[t[j]], v[t[j + 2]] - v[t[j]]);
                if (Vector3.Dot(c, c) > 1e-12f) Check(Vector3.Dot(c, nrm[t[j]]) > 0f, "winding agrees with the normals");
                tris++;
            }
        }
        Console.WriteLine(tris + " triangles on the wall");

        // Leave: the sectors are evicted, their objects recycled; come back: meshed again.
        var far = new double[16];
        OccludeFrames.PoseFromUnity(Matrix4x4.TRS(new Vector3(0f, 0f, -100f), Quaternion.identity, Vector3.one), far);
        var k = new Intrinsics(DW, DH, fx, fx, cx, cy);
        meshes.Engine.SetCamera(0, k, far);
        for (int i = 0; i < 20 && meshes.SectorCount > 0; i++) Call(meshes, "LateUpdate");
        Check(meshes.SectorCount == 0, "all sector objects gone after leaving");
        var near = new double[16];
        OccludeFrames.PoseFromUnity(Matrix4x4.TRS(camGo.transform.position, camGo.transform.rotation, Vector3.one), near);
        meshes.Engine.SetCamera(0, k, near);
        for (int i = 0; i < 20 && meshes.SectorCount < n; i++) Call(meshes, "LateUpdate");
        Check(meshes.SectorCount == n, "the sectors come back when the camera returns");

        Call(meshes, "OnDisable");
        Check(meshes.Engine == null && meshes.SectorCount == 0, "disable releases the engine and the objects");
    }
}
