/* Fuse synthetic frames of a wall into Occlude through the C ABI and read the mesh.
 *
 *   cargo build -p occlude-c --release
 *   cc -std=c99 -Wall -Wextra -Werror -Ibindings/c/include bindings/c/examples/fuse.c \
 *      -Ltarget/release -locclude -Wl,-rpath,"$PWD/target/release" -lm -o target/fuse
 *   ./target/fuse
 *
 * Exits 0 when every check passes. The camera frame is OpenCV's (x right, y down,
 * z forward); poses are world_from_camera, row-major 4x4. */
#include "occlude.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#define W 160
#define H 120
#define FRAMES 5
#define WALL_Z 0.5 /* the wall is the world plane z = 0.5 m */

static int check(OccludeStatus s, const char *what) {
  if (s == OCCLUDE_STATUS_OK) return 1;
  char msg[512];
  occlude_last_error(msg, sizeof msg, NULL);
  fprintf(stderr, "%s failed with %s: %s\n", what, occlude_status_string(s), msg);
  return 0;
}

#define CHECK(call)                   \
  do {                                \
    if (!check((call), #call)) exit(1); \
  } while (0)

int main(void) {
  OccludeConfig cfg = {.struct_size = sizeof cfg}; /* sized struct: set struct_size first */
  CHECK(occlude_config_default(&cfg));
  cfg.voxel_size_m = 0.02f;
  cfg.sector_bricks = 2; /* small sectors: several mesh events */

  OccludeReconstruction *recon = NULL;
  CHECK(occlude_create(&cfg, &recon));

  OccludeIntrinsics k = {W, H, 120.0f, 120.0f, (W - 1) / 2.0f, (H - 1) / 2.0f};
  static uint16_t depth_mm[W * H];
  static float depth_m[W * H];

  for (int f = 0; f < FRAMES; ++f) {
    /* Camera translated along x, looking along +z at the wall (identity rotation). */
    double cam_x = -0.1 + 0.05 * f, cam_z = -0.7;
    double pose[16] = {1, 0, 0, cam_x, 0, 1, 0, 0.0, 0, 0, 1, cam_z, 0, 0, 0, 1};
    float z = (float)(WALL_Z - cam_z); /* z-depth of a fronto-parallel wall */
    for (int i = 0; i < W * H; ++i) {
      depth_m[i] = z;
      depth_mm[i] = (uint16_t)lrintf(z * 1000.0f);
    }
    OccludeIntegrateStats st;
    if (f % 2 == 0)
      CHECK(occlude_integrate_depth_f32(recon, depth_m, sizeof depth_m, 0, &k, pose, f / 30.0, 0, &st));
    else
      CHECK(occlude_integrate_depth_u16(recon, depth_mm, sizeof depth_mm, 0, &k, 0.001f, pose, f / 30.0, 1, &st));
    printf("frame %d: %llu valid pixels, %llu bricks allocated, %.2f ms\n", f, (unsigned long long)st.valid,
           (unsigned long long)st.bricks_allocated, st.allocate_ms + st.integrate_ms);

    size_t n_events = 0;
    CHECK(occlude_update_mesh(recon, &n_events));
    OccludeMeshEvent *events = malloc((n_events ? n_events : 1) * sizeof *events);
    size_t written = 0;
    CHECK(occlude_mesh_events(recon, events, n_events, &written));
    int added = 0, updated = 0, removed = 0;
    for (size_t i = 0; i < written; ++i) {
      added += events[i].kind == OCCLUDE_MESH_EVENT_KIND_ADDED;
      updated += events[i].kind == OCCLUDE_MESH_EVENT_KIND_UPDATED;
      removed += events[i].kind == OCCLUDE_MESH_EVENT_KIND_REMOVED;
    }
    printf("  mesh events: %d added, %d updated, %d removed\n", added, updated, removed);
    if (f == 0 && (added == 0 || updated != 0)) {
      fprintf(stderr, "first update must only add sectors\n");
      return 1;
    }
    /* Copy one sector's mesh: ask for the sizes, then fill caller-owned buffers. */
    if (written > 0) {
      size_t nv = 0, ni = 0;
      CHECK(occlude_sector_mesh_size(recon, events[0].key, &nv, &ni));
      if (events[0].kind != OCCLUDE_MESH_EVENT_KIND_REMOVED && ni != 3 * (size_t)events[0].triangle_count) {
        fprintf(stderr, "sector size disagrees with its event\n");
        return 1;
      }
      float *pos = malloc(3 * nv * sizeof *pos + 1);
      uint32_t *idx = malloc(ni * sizeof *idx + 1);
      size_t vw = 0, iw = 0;
      CHECK(occlude_copy_sector_mesh(recon, events[0].key, pos, NULL, nv, idx, ni, &vw, &iw));
      free(pos);
      free(idx);
    }
    free(events);
  }

  /* The merged mesh: every vertex must lie on the wall. */
  size_t nv = 0, ni = 0;
  CHECK(occlude_merged_mesh_size(recon, &nv, &ni));
  float *pos = malloc(3 * nv * sizeof *pos);
  float *nrm = malloc(3 * nv * sizeof *nrm);
  uint32_t *idx = malloc(ni * sizeof *idx);
  size_t vw = 0, iw = 0;
  /* Too small a buffer is refused with BUFFER_SIZE and copies nothing. */
  if (occlude_copy_merged_mesh(recon, pos, nrm, nv - 1, idx, ni, &vw, &iw) != OCCLUDE_STATUS_BUFFER_SIZE) {
    fprintf(stderr, "expected OCCLUDE_STATUS_BUFFER_SIZE\n");
    return 1;
  }
  CHECK(occlude_copy_merged_mesh(recon, pos, nrm, nv, idx, ni, &vw, &iw));
  double max_err = 0.0;
  for (size_t i = 0; i < vw; ++i) max_err = fmax(max_err, fabs(pos[3 * i + 2] - WALL_Z));
  for (size_t i = 0; i < iw; ++i)
    if (idx[i] >= vw) {
      fprintf(stderr, "index out of range\n");
      return 1;
    }
  printf("merged mesh: %zu vertices, %zu triangles, max distance to the wall %.2f mm\n", vw, iw / 3, max_err * 1e3);
  if (iw == 0 || max_err > 0.1 * cfg.voxel_size_m) {
    fprintf(stderr, "mesh is empty or off the wall\n");
    return 1;
  }

  /* Hit tests: rays from a camera position towards the wall land on it, with the normal
     pointing back at the camera. */
  float origins[6] = {0.0f, 0.0f, -0.7f, 0.1f, -0.05f, -0.7f};
  float dirs[6] = {0.0f, 0.0f, 1.0f, 0.1f, 0.0f, 1.0f};
  OccludeRayHit hits[2];
  CHECK(occlude_raycast(recon, origins, dirs, 2, 5.0f, 1.0f, hits));
  for (int i = 0; i < 2; ++i) {
    printf("ray %d: hit %u at z = %.4f m, distance %.4f m, normal z %.3f\n", i, hits[i].hit, hits[i].position.z,
           hits[i].distance_m, hits[i].normal.z);
    if (!hits[i].hit || fabsf(hits[i].position.z - (float)WALL_Z) > 0.1f * cfg.voxel_size_m || hits[i].normal.z > -0.9f) {
      fprintf(stderr, "hit test missed the wall\n");
      return 1;
    }
  }

  /* Bad input: a non-rigid pose is rejected with its own code and a message. */
  double bad_pose[16] = {2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  OccludeMemory before, after;
  CHECK(occlude_memory(recon, &before));
  OccludeStatus s = occlude_integrate_depth_f32(recon, depth_m, sizeof depth_m, 0, &k, bad_pose, 1.0, 0, NULL);
  char msg[256];
  size_t len = 0;
  occlude_last_error(msg, sizeof msg, &len);
  printf("bad pose -> %s: %s\n", occlude_status_string(s), msg);
  CHECK(occlude_memory(recon, &after));
  if (s != OCCLUDE_STATUS_INVALID_POSE || len == 0 || before.bricks != after.bricks) return 1;
  /* A buffer one byte short of width x height samples. */
  double good_pose[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, -0.7, 0, 0, 0, 1};
  if (occlude_integrate_depth_f32(recon, depth_m, sizeof depth_m - 1, 0, &k, good_pose, 1.0, 0, NULL) !=
      OCCLUDE_STATUS_BUFFER_SIZE)
    return 1;

  OccludeTiming t;
  CHECK(occlude_timing(recon, "fusion", &t));
  printf("fusion p50 %.2f ms, max %.2f ms over %llu frames; %llu bricks, %llu bytes of voxels\n", t.p50_ms, t.max_ms,
         (unsigned long long)t.count, (unsigned long long)after.bricks, (unsigned long long)after.live_voxels_bytes);
  free(pos);
  free(nrm);
  free(idx);
  CHECK(occlude_destroy(recon));
  puts("ok");
  return 0;
}
