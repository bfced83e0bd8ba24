// Owns an Occlude Engine, ticks it once per frame under a budget and turns its mesh
// events into one child GameObject per sector (MeshFilter + MeshRenderer with the
// depth-only occlusion material). Depth comes from OccludeARFoundationFeed or from your
// own code through Engine.SubmitDepth*.
using System;
using System.Collections.Generic;
using UnityEngine;
using UnityEngine.Rendering;

namespace Occlude
{
    [DisallowMultipleComponent]
    public sealed class OccludeSectorMeshes : MonoBehaviour
    {
        [Tooltip("Voxel edge, metres.")] public float voxelSize = 0.03f;
        [Tooltip("Sector edge in bricks of 8 voxels.")] public int sectorBricks = 8;
        [Tooltip("Depth beyond this is ignored, metres.")] public float maxDepth = 4f;
        [Tooltip("Engine time per frame, ms (fusion, meshing, residency).")] public float tickBudgetMs = 4f;
        [Tooltip("Run fusion on the GPU when an adapter can be used (falls back to the CPU).")] public bool gpuBackend;
        [Tooltip("Writes depth only: real geometry hides virtual objects behind it.")] public Material occlusionMaterial;
        [Tooltip("Optional map file: loaded on enable when it exists.")] public string mapPath = "";

        Engine engine;
        readonly Dictionary<SectorKey, MeshFilter> live = new Dictionary<SectorKey, MeshFilter>();
        readonly Stack<MeshFilter> pool = new Stack<MeshFilter>();
        readonly List<Vector3> vertices = new List<Vector3>();
        readonly List<Vector3> normals = new List<Vector3>();
        readonly List<int> triangles = new List<int>();
        TickReport lastReport;

        /// <summary>The engine (null while disabled). Submit depth to it from any thread.</summary>
        public Engine Engine { get { return engine; } }
        /// <summary>The report of the last tick.</summary>
        public TickReport LastReport { get { return lastReport; } }
        /// <summary>Sectors that currently have a mesh object.</summary>
        public int SectorCount { get { return live.Count; } }
        /// <summary>The mesh object of a sector, or null.</summary>
        public MeshFilter SectorObject(SectorKey key)
        {
            MeshFilter f;
            return live.TryGetValue(key, out f) ? f : null;
        }

        /// <summary>The engine configuration this component asks for.</summary>
        public EngineConfig Config()
        {
            var c = EngineConfig.Default();
            c.VoxelSizeM = voxelSize;
            c.SectorBricks = sectorBricks;
            c.MaxDepthM = maxDepth;
            c.ActiveRangeM = Math.Max(c.ActiveRangeM, maxDepth + 1f);
            c.Backend = gpuBackend ? Backend.Gpu : Backend.Cpu;
            return c;
        }

        void OnEnable()
        {
            var c = Config();
            engine = !string.IsNullOrEmpty(mapPath) && System.IO.File.Exists(mapPath)
                ? Engine.Load(mapPath, c.WithMapFile(mapPath))
                : Engine.Create(c);
            if (gpuBackend && engine.Backend == Backend.Cpu)
                Debug.LogWarning("Occlude runs on the CPU: " + engine.FallbackReason());
            if (occlusionMaterial == null)
            {
                var shader = Shader.Find("Occlude/DepthOnly");
                if (shader != null) occlusionMaterial = new Material(shader);
            }
        }

        void OnDisable()
        {
            foreach (var f in live.Values) Recycle(f);
            live.Clear();
            if (engine != null) engine.Dispose();
            engine = null;
        }

        void LateUpdate()
        {
            if (engine == null) return;
            lastReport = engine.Tick(tickBudgetMs);
            if (lastReport.ErrorCount > 0) Debug.LogWarning("Occlude: " + engine.TickErrors());
            Apply(engine.DrainEvents());
        }

        /// <summary>Apply drained events: create, update or recycle sector objects.</summary>
        public void Apply(EventBatch events)
        {
            for (int i = 0; i < events.Count; i++)
            {
                var ev = events[i];
                MeshFilter f;
                bool has = live.TryGetValue(ev.Key, out f);
                if (ev.Kind == MeshEventKind.Removed)
                {
                    if (has)
                    {
                        live.Remove(ev.Key);
                        Recycle(f);
                    }
                    continue;
                }
                if (!has)
                {
                    f = pool.Count > 0 ? pool.Pop() : NewSectorObject();
                    f.gameObject.SetActive(true);
                    f.gameObject.name = "Occlude sector " + ev.Key; // on creation only: no per-update garbage
                    live.Add(ev.Key, f);
                }
                OccludeFrames.ToUnity(ev.Mesh, vertices, normals, triangles);
                var mesh = f.sharedMesh;
                mesh.Clear();
                mesh.indexFormat = vertices.Count > 65535 ? IndexFormat.UInt32 : IndexFormat.UInt16;
                mesh.SetVertices(vertices);
                mesh.SetNormals(normals);
                mesh.SetTriangles(triangles, 0);
                mesh.RecalculateBounds();
            }
        }

        MeshFilter NewSectorObject()
        {
            var go = new GameObject("Occlude sector");
            go.transform.SetParent(transform, false);
            var f = go.AddComponent<MeshFilter>();
            var mesh = new Mesh();
            mesh.MarkDynamic();
            f.sharedMesh = mesh;
            var r = go.AddComponent<MeshRenderer>();
            r.sharedMaterial = occlusionMaterial;
            r.shadowCastingMode = ShadowCastingMode.Off;
            r.receiveShadows = false;
            return f;
        }

        void Recycle(MeshFilter f)
        {
            f.sharedMesh.Clear();
            f.gameObject.SetActive(false);
            pool.Push(f);
        }

        /// <summary>Save the map (every tier) to a file Load can read.</summary>
        public SaveReport SaveMap(string path) { return engine.Save(path); }
    }
}
