/* The real-time engine through the C ABI: a camera walks a synthetic room (depth it
 * renders itself, half of the frames as millimetre images with padded rows, as
 * ARFoundation's XRCpuImage planes have), one tick per frame under an 8 ms budget, mesh
 * events kept in a per-sector table, then a save / load round trip.
 *
 *   cargo build -p occlude-c --release
 *   cc -std=c99 -Wall -Wextra -Werror -Ibindings/c/include bindings/c/examples/engine.c \
 *      -Ltarget/release -locclude -Wl,-rpath,"$PWD/target/release" -lm -o target/engine
 *   ./target/engine [scratch-dir [gpu]]      (default: /tmp, CPU backend)
 *
 * With "gpu" the engine asks for the GPU backend and says whether it got it (with
 * OCCLUDE_REQUIRE_GPU=1 a fallback to the CPU is a failure).
 * Exits 0 when every check passes. */
#include "occlude.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define W 160
#define H 120
#define STRIDE_SAMPLES 192 /* padded rows: 384 bytes per row for 160 samples */
#define FRAMES 60
#define MAX_SECTORS 4096
/* The room: walls at x = +-RX, y = +-RY, z = +-RZ metres. */
#define RX 2.0
#define RY 1.5
#define RZ 2.0

static void fail(const char *what) {
  fprintf(stderr, "FAILED: %s\n", what);
  exit(1);
}

static void check(OccludeStatus s, const char *what) {
  if (s == OCCLUDE_STATUS_OK) return;
  char msg[512];
  occlude_last_error(msg, sizeof msg, NULL);
  fprintf(stderr, "%s failed with %s: %s\n", what, occlude_status_string(s), msg);
  exit(1);
}
#define CHECK(call) check((call), #call)

/* Camera pose at frame f: on a circle of 0.5 m around the centre, turning about y. */
static void pose_at(int f, double pose[16]) {
  double a = 2.0 * 3.14159265358979 * f / FRAMES, yaw = 1.5 * a;
  double c = cos(yaw), s = sin(yaw);
  double m[16] = {c, 0, s, 0.5 * cos(a), 0, 1, 0, 0.1 * sin(a), -s, 0, c, 0.5 * sin(a), 0, 0, 0, 1};
  memcpy(pose, m, sizeof m);
}

/* z-depth of the room wall seen through pixel (u, v), metres. */
static double room_depth(const double pose[16], const OccludeIntrinsics *k, int u, int v) {
  double dc[3] = {(u - k->cx) / k->fx, (v - k->cy) / k->fy, 1.0}; /* camera ray with z = 1 */
  double o[3] = {pose[3], pose[7], pose[11]}, b[3] = {RX, RY, RZ}, t = 1e9;
  for (int i = 0; i < 3; ++i) {
    double d = pose[4 * i] * dc[0] + pose[4 * i + 1] * dc[1] + pose[4 * i + 2] * dc[2];
    if (fabs(d) > 1e-12) {
      double ti = ((d > 0 ? b[i] : -b[i]) - o[i]) / d;
      if (ti > 0 && ti < t) t = ti;
    }
  }
  return t; /* ray parameter with camera z = 1, i.e. z-depth */
}

typedef struct {
  OccludeSectorKey key;
  uint64_t version;
  int meshed;
} Sector;
static Sector sectors[MAX_SECTORS];
static size_t n_sectors;

static Sector *find(OccludeSectorKey k, int create) {
  for (size_t i = 0; i < n_sectors; ++i)
    if (sectors[i].key.x == k.x && sectors[i].key.y == k.y && sectors[i].key.z == k.z) return &sectors[i];
  if (!create || n_sectors == MAX_SECTORS) return NULL;
  Sector *s = &sectors[n_sectors++];
  s->key = k;
  s->version = 0;
  s->meshed = 0;
  return s;
}

/* Apply drained events to the sector table, checking what the ABI promises. Returns
 * the number of events. */
static size_t apply_events(OccludeEngine *e) {
  const OccludeEngineEvent *ev = NULL;
  size_t n = 0;
  CHECK(occlude_engine_drain_events(e, &ev, &n));
  for (size_t i = 0; i < n; ++i) {
    Sector *s = find(ev[i].key, 1);
    if (!s) fail("sector table full");
    if (ev[i].version <= s->version) fail("mesh versions increase per sector");
    s->version = ev[i].version;
    const OccludeMeshView *m = &ev[i].mesh;
    switch (ev[i].kind) {
      case OCCLUDE_MESH_EVENT_KIND_ADDED:
      case OCCLUDE_MESH_EVENT_KIND_UPDATED:
        if ((ev[i].kind == OCCLUDE_MESH_EVENT_KIND_ADDED) == (s->meshed != 0)) fail("added iff not meshed");
        if (m->index_count != 3 * ev[i].triangle_count || m->index_count == 0) fail("mesh matches its event");
        for (size_t j = 0; j < m->index_count; ++j)
          if (m->indices[j] >= m->vertex_count) fail("index out of range");
        s->meshed = 1;
        break;
      case OCCLUDE_MESH_EVENT_KIND_REMOVED:
        if (!s->meshed || m->vertex_count != 0 || m->positions != NULL) fail("removed: was meshed, no mesh");
        s->meshed = 0;
        break;
      default:
        fail("unknown event kind");
    }
  }
  return n;
}

static size_t meshed_in_table(void) {
  size_t n = 0;
  for (size_t i = 0; i < n_sectors; ++i) n += sectors[i].meshed;
  return n;
}

static size_t meshed_in_engine(OccludeEngine *e) {
  size_t n = 0;
  OccludeStatus s = occlude_engine_meshed_sectors(e, NULL, 0, &n); /* count only */
  if (s != OCCLUDE_STATUS_OK && s != OCCLUDE_STATUS_BUFFER_SIZE) check(s, "occlude_engine_meshed_sectors");
  return n;
}

/* Tick with all the time needed until nothing is queued, pending or being meshed. */
static void settle(OccludeEngine *e) {
  for (int i = 0; i < 50; ++i) {
    OccludeTickReport r = {.struct_size = sizeof r};
    CHECK(occlude_engine_tick(e, INFINITY, &r));
    size_t events = apply_events(e);
    if (events == 0 && r.frames_queued == 0 && !r.frame_in_progress && r.sectors_deferred == 0 && r.restored == 0)
      return;
  }
  fail("the engine settles");
}

int main(int argc, char **argv) {
  const char *dir = argc > 1 ? argv[1] : "/tmp";
  uint32_t major = 0, minor = 0, patch = 0;
  CHECK(occlude_version(&major, &minor, &patch));
  printf("occlude %u.%u.%u (header %s)\n", major, minor, patch, OCCLUDE_VERSION_STRING);
  if (major != OCCLUDE_VERSION_MAJOR || minor != OCCLUDE_VERSION_MINOR) fail("library matches the header");

  OccludeEngineConfig cfg = {.struct_size = 4}; /* too small: refused, nothing written */
  if (occlude_engine_config_default(&cfg) != OCCLUDE_STATUS_STRUCT_SIZE) fail("struct_size is checked");
  cfg.struct_size = sizeof cfg;
  CHECK(occlude_engine_config_default(&cfg));
  cfg.voxel_size_m = 0.04f;
  cfg.sector_bricks = 4; /* 1.28 m sectors */
  int want_gpu = argc > 2 && strcmp(argv[2], "gpu") == 0;
  if (want_gpu) cfg.backend = OCCLUDE_BACKEND_GPU;
  OccludeEngine *e = NULL;
  CHECK(occlude_engine_create(&cfg, &e));
  OccludeBackend backend;
  CHECK(occlude_engine_backend(e, &backend));
  char reason[512] = "";
  CHECK(occlude_engine_fallback_reason(e, reason, sizeof reason, NULL));
  printf("backend: %s%s%s\n", backend == OCCLUDE_BACKEND_GPU ? "GPU" : "CPU", reason[0] ? ", fallback: " : "", reason);
  if (want_gpu && backend != OCCLUDE_BACKEND_GPU) {
    const char *req = getenv("OCCLUDE_REQUIRE_GPU");
    if (req && strcmp(req, "1") == 0) fail("OCCLUDE_REQUIRE_GPU=1 but the engine fell back to the CPU");
  }

  OccludeIntrinsics k = {W, H, 130.0f, 130.0f, (W - 1) / 2.0f, (H - 1) / 2.0f};
  static uint16_t depth_mm[STRIDE_SAMPLES * H]; /* padded rows */
  static float depth_m[W * H];                  /* packed */
  for (size_t i = 0; i < sizeof depth_mm / sizeof *depth_mm; ++i) depth_mm[i] = 0xdead; /* padding: garbage */
  double pose[16];
  size_t events = 0;
  for (int f = 0; f < FRAMES; ++f) {
    pose_at(f, pose);
    for (int v = 0; v < H; ++v)
      for (int u = 0; u < W; ++u) {
        double z = room_depth(pose, &k, u, v);
        depth_m[v * W + u] = (float)z;
        depth_mm[v * STRIDE_SAMPLES + u] = (uint16_t)lrint(z * 1000.0);
      }
    if (f % 2 == 0)
      CHECK(occlude_engine_submit_depth_u16(e, depth_mm, sizeof depth_mm, STRIDE_SAMPLES * sizeof(uint16_t), &k,
                                            0.001f, pose, f / 30.0, 0));
    else
      CHECK(occlude_engine_submit_depth_f32(e, depth_m, sizeof depth_m, 0, &k, pose, f / 30.0, 0));
    OccludeTickReport r = {.struct_size = sizeof r};
    CHECK(occlude_engine_tick(e, 8.0, &r));
    events += apply_events(e);
    if (f % 15 == 0)
      printf("frame %2d: tick %.2f ms (fuse %.2f, mesh %.2f), %llu sectors meshed, %llu deferred\n", f, r.total_ms,
             r.fuse_ms, r.mesh_ms, (unsigned long long)r.sectors_meshed, (unsigned long long)r.sectors_deferred);
  }
  settle(e);
  size_t meshed = meshed_in_engine(e);
  printf("%zu events, %zu sectors meshed (table: %zu)\n", events, meshed, meshed_in_table());
  if (meshed < 8 || meshed != meshed_in_table()) fail("the event stream reproduces the engine's sector set");

  /* Every vertex of the merged mesh lies on a wall of the room. */
  OccludeMeshView m;
  CHECK(occlude_engine_merged_mesh(e, &m));
  double worst = 0.0;
  for (size_t i = 0; i < m.vertex_count; ++i) {
    const float *p = &m.positions[3 * i];
    double d = fmin(fabs(RX - fabs(p[0])), fmin(fabs(RY - fabs(p[1])), fabs(RZ - fabs(p[2]))));
    worst = fmax(worst, d);
  }
  printf("merged mesh: %zu vertices, %zu triangles, farthest vertex %.1f mm from a wall\n", m.vertex_count,
         m.index_count / 3, worst * 1e3);
  if (m.index_count == 0 || worst > 1.5 * cfg.voxel_size_m) fail("mesh on the walls");

  /* What the camera sees, nearest first. */
  const OccludeDrawItem *items = NULL;
  size_t n_items = 0;
  CHECK(occlude_engine_draw_list(e, &k, pose, 0.0f, &items, &n_items));
  for (size_t i = 1; i < n_items; ++i)
    if (items[i].distance_m < items[i - 1].distance_m) fail("draw list sorted by distance");
  if (n_items == 0 || n_items > meshed) fail("draw list is a culled subset");

  OccludeEngineMemory mem = {.struct_size = sizeof mem};
  OccludeEngineTotals tot = {.struct_size = sizeof tot};
  OccludeTiming t;
  CHECK(occlude_engine_memory(e, &mem));
  CHECK(occlude_engine_totals(e, &tot));
  CHECK(occlude_engine_tick_timing(e, &t));
  printf("draw list %zu sectors; %llu frames fused, %llu dropped; tick p50 %.2f ms, p99 %.2f ms; %.1f MiB accounted\n",
         n_items, (unsigned long long)tot.frames_fused, (unsigned long long)tot.frames_dropped, t.p50_ms, t.p99_ms,
         mem.accounted_ram_bytes / 1048576.0);
  if (tot.frames_fused + tot.frames_dropped != FRAMES) fail("every frame fused or dropped");

  /* Bad input is refused with its own status and leaves the queue alone. */
  double bad[16];
  memcpy(bad, pose, sizeof bad);
  bad[0] = 2.0; /* not a rotation */
  OccludeStatus s = occlude_engine_submit_depth_f32(e, depth_m, sizeof depth_m, 0, &k, bad, 0.0, 0);
  if (s != OCCLUDE_STATUS_INVALID_POSE) fail("a non-rigid pose is refused");
  s = occlude_engine_submit_depth_u16(e, depth_mm, sizeof depth_mm, 2 * W - 2, &k, 0.001f, pose, 0.0, 0);
  if (s != OCCLUDE_STATUS_INVALID_ARGUMENT) fail("a stride shorter than a row is refused");
  printf("bad stride -> %s\n", occlude_status_string(s));

  /* Save, load into a new engine: the same map bit for bit, meshed again once a camera
   * looks at it. */
  char path[1024];
  snprintf(path, sizeof path, "%s/occlude-engine-example.occmap", dir);
  OccludeSaveReport saved;
  uint64_t digest = 0, loaded_digest = 1;
  CHECK(occlude_engine_save(e, path, &saved));
  CHECK(occlude_engine_content_digest(e, &digest));
  OccludeEngine *l = NULL;
  CHECK(occlude_engine_load(path, NULL, &l));
  CHECK(occlude_engine_content_digest(l, &loaded_digest));
  printf("saved %llu sectors in %llu bytes; digests %016llx / %016llx\n", (unsigned long long)saved.sectors,
         (unsigned long long)saved.bytes, (unsigned long long)digest, (unsigned long long)loaded_digest);
  if (digest != loaded_digest) fail("save/load round trip is bit-exact");
  CHECK(occlude_engine_set_camera(l, 0, &k, pose, 0.0f));
  memset(sectors, 0, sizeof sectors);
  n_sectors = 0;
  settle(l);
  if (meshed_in_engine(l) != meshed || meshed_in_table() != meshed) fail("the loaded map meshes the same sectors");
  CHECK(occlude_engine_destroy(l));
  CHECK(occlude_engine_destroy(e));
  remove(path);
  puts("ok");
  return 0;
}
