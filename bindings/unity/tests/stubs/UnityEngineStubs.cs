// Minimal stand-ins for the UnityEngine types the package's runtime scripts use, so CI
// can compile those scripts with Mono (no Unity there) and run their logic in tests.
// Signatures follow Unity's; behaviour is only what the tests need (no rendering, no
// lifecycle: tests call OnEnable / LateUpdate themselves, as the engine loop would).
// Not shipped: the package compiles against the real UnityEngine.
using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public class Object
    {
        public string name;
        public static void Destroy(Object o) { }
    }

    public class Component : Object
    {
        internal GameObject owner;
        public GameObject gameObject { get { return owner; } }
        public Transform transform { get { return owner.transform; } }
        public T GetComponent<T>() where T : Component { return owner.GetComponent<T>(); }
    }

    public class Behaviour : Component { public bool enabled = true; }

    public class MonoBehaviour : Behaviour { }

    public sealed class Transform : Component
    {
        public Transform parent;
        public Vector3 position;
        public Quaternion rotation = Quaternion.identity;
        public void SetParent(Transform p, bool worldPositionStays) { parent = p; }
    }

    public sealed class GameObject : Object
    {
        readonly List<Component> components = new List<Component>();
        public readonly Transform transform;
        public bool activeSelf = true;

        public GameObject(string name)
        {
            this.name = name;
            transform = new Transform { owner = this };
            components.Add(transform);
        }

        public T AddComponent<T>() where T : Component, new()
        {
            var c = new T { owner = this };
            components.Add(c);
            return c;
        }

        public T GetComponent<T>() where T : Component
        {
            foreach (var c in components)
                if (c is T) return (T)c;
            return null;
        }

        public void SetActive(bool value) { activeSelf = value; }
    }

    public sealed class Shader : Object
    {
        public static Shader Find(string name) { return null; }
    }

    public sealed class Material : Object
    {
        public Material(Shader shader) { }
    }

    public sealed class Mesh : Object
    {
        readonly List<Vector3> v = new List<Vector3>();
        readonly List<Vector3> n = new List<Vector3>();
        readonly List<int> t = new List<int>();
        public Rendering.IndexFormat indexFormat;
        public bool dynamic;

        public void Clear() { v.Clear(); n.Clear(); t.Clear(); }
        public void MarkDynamic() { dynamic = true; }
        public void SetVertices(List<Vector3> vertices) { v.Clear(); v.AddRange(vertices); }
        public void SetNormals(List<Vector3> normals) { n.Clear(); n.AddRange(normals); }
        public void SetTriangles(List<int> triangles, int submesh)
        {
            foreach (var i in triangles)
                if (i < 0 || i >= v.Count) throw new ArgumentException("Mesh.SetTriangles: index out of bounds");
            if (indexFormat == Rendering.IndexFormat.UInt16 && v.Count > 65535)
                throw new ArgumentException("Mesh.SetTriangles: too many vertices for 16-bit indices");
            t.Clear();
            t.AddRange(triangles);
        }
        public void RecalculateBounds() { }
        public int vertexCount { get { return v.Count; } }
        public Vector3[] vertices { get { return v.ToArray(); } }
        public Vector3[] normals { get { return n.ToArray(); } }
        public int[] triangles { get { return t.ToArray(); } }
    }

    public sealed class MeshFilter : Component { public Mesh sharedMesh; }

    public sealed class MeshRenderer : Component
    {
        public Material sharedMaterial;
        public Rendering.ShadowCastingMode shadowCastingMode;
        public bool receiveShadows = true;
    }

    public static class Debug
    {
        public static readonly List<string> Logged = new List<string>();
        public static void Log(object m) { Logged.Add(m.ToString()); }
        public static void LogWarning(object m) { Logged.Add("warning: " + m); }
    }

    public enum ScreenOrientation { Portrait = 1, PortraitUpsideDown = 2, LandscapeLeft = 3, LandscapeRight = 4, AutoRotation = 5 }

    public static class Screen { public static ScreenOrientation orientation = ScreenOrientation.LandscapeLeft; }

    [AttributeUsage(AttributeTargets.Field)]
    public sealed class TooltipAttribute : Attribute { public TooltipAttribute(string t) { } }

    [AttributeUsage(AttributeTargets.Class)]
    public sealed class DisallowMultipleComponent : Attribute { }

    public struct Vector2 { public float x, y; public Vector2(float x, float y) { this.x = x; this.y = y; } }

    public struct Vector2Int { public int x, y; public Vector2Int(int x, int y) { this.x = x; this.y = y; } }

    public struct Vector3
    {
        public float x, y, z;
        public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; }
        public static Vector3 zero { get { return new Vector3(0, 0, 0); } }
        public static Vector3 one { get { return new Vector3(1, 1, 1); } }
        public static Vector3 operator +(Vector3 a, Vector3 b) { return new Vector3(a.x + b.x, a.y + b.y, a.z + b.z); }
        public static Vector3 operator -(Vector3 a, Vector3 b) { return new Vector3(a.x - b.x, a.y - b.y, a.z - b.z); }
        public static Vector3 operator *(Vector3 a, float s) { return new Vector3(a.x * s, a.y * s, a.z * s); }
        public static float Dot(Vector3 a, Vector3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
        public static Vector3 Cross(Vector3 a, Vector3 b)
        {
            return new Vector3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
        }
        public override string ToString() { return "(" + x + ", " + y + ", " + z + ")"; }
    }

    public struct Quaternion
    {
        public float x, y, z, w;
        public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; }
        public static Quaternion identity { get { return new Quaternion(0, 0, 0, 1); } }
        public static Quaternion AngleAxis(float deg, Vector3 axis)
        {
            double h = deg * Math.PI / 360.0, l = Math.Sqrt(Vector3.Dot(axis, axis));
            float s = (float)(Math.Sin(h) / l);
            return new Quaternion(axis.x * s, axis.y * s, axis.z * s, (float)Math.Cos(h));
        }
        public static Quaternion operator *(Quaternion a, Quaternion b)
        {
            return new Quaternion(
                a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
                a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
                a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
                a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z);
        }
        /// <summary>Unity's order: z, then x, then y.</summary>
        public static Quaternion Euler(float x, float y, float z)
        {
            return AngleAxis(y, new Vector3(0, 1, 0)) * AngleAxis(x, new Vector3(1, 0, 0)) * AngleAxis(z, new Vector3(0, 0, 1));
        }
    }

    public struct Matrix4x4
    {
        float[] m; // row-major; null = zero matrix

        public float this[int row, int col]
        {
            get { return m == null ? 0f : m[row * 4 + col]; }
            set { if (m == null) m = new float[16]; m[row * 4 + col] = value; }
        }

        public static Matrix4x4 identity
        {
            get
            {
                var r = new Matrix4x4();
                for (int i = 0; i < 4; i++) r[i, i] = 1f;
                return r;
            }
        }

        public static Matrix4x4 Rotate(Quaternion q) { return TRS(Vector3.zero, q, Vector3.one); }

        public static Matrix4x4 TRS(Vector3 t, Quaternion q, Vector3 s)
        {
            float x = q.x, y = q.y, z = q.z, w = q.w;
            var r = identity;
            r[0, 0] = (1 - 2 * (y * y + z * z)) * s.x; r[0, 1] = 2 * (x * y - z * w) * s.y; r[0, 2] = 2 * (x * z + y * w) * s.z;
            r[1, 0] = 2 * (x * y + z * w) * s.x; r[1, 1] = (1 - 2 * (x * x + z * z)) * s.y; r[1, 2] = 2 * (y * z - x * w) * s.z;
            r[2, 0] = 2 * (x * z - y * w) * s.x; r[2, 1] = 2 * (y * z + x * w) * s.y; r[2, 2] = (1 - 2 * (x * x + y * y)) * s.z;
            r[0, 3] = t.x; r[1, 3] = t.y; r[2, 3] = t.z;
            return r;
        }

        public static Matrix4x4 operator *(Matrix4x4 a, Matrix4x4 b)
        {
            var r = new Matrix4x4();
            for (int i = 0; i < 4; i++)
                for (int j = 0; j < 4; j++)
                {
                    float s = 0;
                    for (int k = 0; k < 4; k++) s += a[i, k] * b[k, j];
                    r[i, j] = s;
                }
            return r;
        }

        public Vector3 MultiplyPoint(Vector3 p)
        {
            return new Vector3(
                this[0, 0] * p.x + this[0, 1] * p.y + this[0, 2] * p.z + this[0, 3],
                this[1, 0] * p.x + this[1, 1] * p.y + this[1, 2] * p.z + this[1, 3],
                this[2, 0] * p.x + this[2, 1] * p.y + this[2, 2] * p.z + this[2, 3]);
        }
    }
}

namespace UnityEngine.Rendering
{
    public enum IndexFormat { UInt16 = 0, UInt32 = 1 }
    public enum ShadowCastingMode { Off = 0, On = 1, TwoSided = 2, ShadowsOnly = 3 }
}
