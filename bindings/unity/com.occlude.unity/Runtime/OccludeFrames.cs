// Conversions between Unity's frames and Occlude's (bindings/c/README.md, "Coordinate
// frames"). Occlude: right-handed world, OpenCV camera (x right, y DOWN, z forward).
// Unity: left-handed, y UP. With S = diag(1, -1, 1) the Occlude world is Unity's seen
// through S:
//   world_from_camera = S * cameraLocalToWorld * S      (PoseFromUnity)
//   Unity vertex / normal = S * Occlude vertex / normal  (negate y)
//   Unity triangle = (i0, i2, i1) for Occlude (i0, i1, i2): S is a reflection, so the
//   winding flips and faces seen from free space stay front faces (Cull Back works).
using System.Collections.Generic;
using UnityEngine;

namespace Occlude
{
    public static class OccludeFrames
    {
        /// <summary>world_from_camera (row-major, 16 doubles, written into `into`) from a
        /// unit-scale camera localToWorld (Matrix4x4.TRS(position, rotation, Vector3.one)):
        /// element (i, j) of S*M*S is M[i, j], negated when exactly one of i, j is the y
        /// row / column.</summary>
        public static void PoseFromUnity(Matrix4x4 cameraLocalToWorld, double[] into)
        {
            for (int i = 0; i < 4; i++)
                for (int j = 0; j < 4; j++)
                    into[i * 4 + j] = ((i == 1) ^ (j == 1) ? -1.0 : 1.0) * cameraLocalToWorld[i, j];
        }

        /// <summary>Rotation that takes a display-oriented camera frame to the sensor's
        /// (the CPU images of ARKit / ARCore are in the sensor's landscape orientation;
        /// the AR camera's transform follows the screen). Degrees about the view axis.</summary>
        public static Matrix4x4 SensorFromDisplay(ScreenOrientation o)
        {
            float deg;
            switch (o)
            {
                case ScreenOrientation.Portrait: deg = -90f; break;
                case ScreenOrientation.PortraitUpsideDown: deg = 90f; break;
                case ScreenOrientation.LandscapeRight: deg = 180f; break;
                default: deg = 0f; break; // LandscapeLeft: the sensor's own orientation
            }
            return Matrix4x4.Rotate(Quaternion.Euler(0f, 0f, deg));
        }

        /// <summary>An Occlude point or normal in Unity coordinates.</summary>
        public static Vector3 ToUnity(float x, float y, float z) { return new Vector3(x, -y, z); }

        /// <summary>Fill reused lists from a mesh the engine owns: y negated, winding
        /// swapped. Allocates nothing once the lists have grown to the largest sector.</summary>
        public static unsafe void ToUnity(MeshView m, List<Vector3> vertices, List<Vector3> normals, List<int> triangles)
        {
            vertices.Clear();
            normals.Clear();
            triangles.Clear();
            int nv = m.VertexCount, ni = m.IndexCount;
            for (int i = 0; i < nv; i++)
            {
                float* p = m.Positions + 3 * i;
                float* n = m.Normals + 3 * i;
                vertices.Add(new Vector3(p[0], -p[1], p[2]));
                normals.Add(new Vector3(n[0], -n[1], n[2]));
            }
            for (int t = 0; t + 2 < ni; t += 3)
            {
                triangles.Add((int)m.Indices[t]);
                triangles.Add((int)m.Indices[t + 2]);
                triangles.Add((int)m.Indices[t + 1]);
            }
        }
    }
}
