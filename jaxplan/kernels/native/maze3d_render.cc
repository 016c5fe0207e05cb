// First-person RGB-D frames of the 3D mazes on XLA:CPU, as an XLA FFI custom call: the
// image of envs/maze3d_render.py's ``render_xla`` (that module's docstring gives the
// camera, the wall walk, the box slabs and the shading; this file computes the same
// quantities in the same float32 operations, each pixel's classification included; only
// exp differs, a polynomial here as in XLA, so a colour may round to the next byte).
//
// XLA:CPU runs that renderer as fused elementwise selects over every pixel, tens of cycles
// a pixel. A frame here is three passes, each over vectors of kLanes (common.h) columns or
// rows:
//   columns: the W pixel columns walk their 2D rays through the wall grid together (the
//            DDA of cast_rays, a lane frozen at its first wall, the walk ending when all
//            lanes are) and keep what a column's pixels share: the wall depth t_w, the
//            wall colour times panel, face light and fog, the box's x-y slab interval and
//            lighting, the ray direction;
//   rows:    the H rows keep what a row's pixels share: the floor or ceiling depth, its
//            fog, the box's height slab;
//   pixels:  row by row, kLanes columns at a time: wall, floor / ceiling or box by depth,
//            the band, baseboard, checker and box shading, then depth and the RGB bytes.
// Frames are independent: blocks of frames spread over XLA's intra-op thread pool.
//
// Inputs (leading dimensions: the batch, any number of them, the same for all):
//   walls  (..., n, n) bool   the layout, n = 2R + 1
//   frame  (..., 11) f32      px, py, cos theta, sin theta, target x, target y, room_size,
//                             gap_size, wall_height, cam_height, box_size
//   camera (..., W + H) f32   x_u (W), then y_v (H)
// Attributes: ``palette`` (P x 3 wall colours), ``shading`` (the constants of
// envs/maze3d_render.py in the order of ``Shading`` below).
// Outputs: rgb (..., H, W, 3) u8, depth (..., H, W) f32.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <vector>

#include <immintrin.h>

#include "common.h"

namespace {

using namespace jaxplan_native;

typedef uint32_t vu __attribute__((vector_size(4 * kLanes)));

constexpr int64_t kFrameFields = 11;
constexpr int64_t kShadingFields = 25;
constexpr int64_t kFramesPerTask = 4;
constexpr int64_t kMaxBlocks = 256;  // column vectors of a row: images up to 256 kLanes wide

// envs/maze3d_render.py's SHADING, in its order.
struct Shading {
  float panel_width, panel_contrast, stripe_from, stripe_to, stripe_light, baseboard_height, baseboard_light;
  float floor_tile, x_face_light, y_face_light, fog_distance, fog_floor, fog_span, checker_base, checker_step;
  float box_top_light, floor_rgb[3], ceiling_rgb[3], box_rgb[3];
};
static_assert(sizeof(Shading) == kShadingFields * sizeof(float), "Shading is the attribute's layout");

struct Problem {
  int64_t B, n, W, H;
  const bool* walls;
  const float* frame;
  const float* camera;
  const float* palette;
  int64_t colours;
  Shading s;
  uint8_t* rgb;
  float* depth;
};

// ------------------------------------------------------------------ vectors of kLanes lanes
inline vf Splat(float x) { return vf{} + x; }
inline vi SplatI(int32_t x) { return vi{} + x; }
inline vf Select(vi m, vf a, vf b) { return m ? a : b; }
inline vi SelectI(vi m, vi a, vi b) { return m ? a : b; }
inline vf Min(vf a, vf b) { return b < a ? b : a; }  // as std::min and std::max
inline vf Max(vf a, vf b) { return a < b ? b : a; }
inline vf ToFloat(vi x) { return __builtin_convertvector(x, vf); }
inline vf Abs(vf x) {
  vi bits;
  std::memcpy(&bits, &x, sizeof bits);
  bits &= 0x7FFFFFFF;
  std::memcpy(&x, &bits, sizeof x);
  return x;
}
inline bool All(vi m) {
  int32_t all = -1;
  for (int l = 0; l < kLanes; ++l) all &= m[l];
  return all != 0;
}
inline vf Floor(vf x) {
#if defined(__AVX512F__)
  return (vf)_mm512_roundscale_ps((__m512)x, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
#elif defined(__AVX__)
  return (vf)_mm256_floor_ps((__m256)x);
#else
  for (int l = 0; l < kLanes; ++l) x[l] = std::floor(x[l]);
  return x;
#endif
}
// q mod 2 for integer-valued floats, as q - 2 floor(q / 2) (the Python form's _parity).
inline vf Parity(vf q) { return q - 2.0f * Floor(q / 2.0f); }

// exp(x): 2^k e^r with k = round(x log2 e), r = x - k ln 2 (ln 2 in two parts) and a
// degree-6 polynomial for e^r (Cephes' expf); x is clipped to where 2^k is a normal float,
// so exp(-inf) gives the smallest normal, which the fog's affine map rounds away.
inline vf Exp(vf x) {
  x = Min(Max(x, Splat(-87.0f)), Splat(88.0f));
  const vf k = Floor(x * 1.44269504088896341f + 0.5f);
  const vf r = x - k * 0.693359375f + k * 2.12194440e-4f;
  vf y = Splat(1.9875691500e-4f);
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  const vi scale = (__builtin_convertvector(k, vi) + 127) << 23;
  vf two_k;
  std::memcpy(&two_k, &scale, sizeof two_k);
  return y * two_k;
}
inline vf Fog(const Shading& s, vf t) { return s.fog_floor + s.fog_span * Exp(-t / s.fog_distance); }

// ws[l] = table[index[l]] (the walk's wall test).
inline vi Gather(const int32_t* table, vi index) {
#if defined(__AVX512F__)
  return (vi)_mm512_i32gather_epi32((__m512i)index, table, 4);
#elif defined(__AVX2__)
  return (vi)_mm256_i32gather_epi32(table, (__m256i)index, 4);
#else
  vi out;
  for (int l = 0; l < kLanes; ++l) out[l] = table[index[l]];
  return out;
#endif
}

// A 32-bit integer mix (the Python form's _hash).
inline vu Hash(vu h) {
  h = h * 0x9E3779B1u;
  h ^= h >> 15;
  h = h * 0x85EBCA77u;
  return h ^ (h >> 13);
}

// n <= kLanes pixels' colours (r, g, b) in [0, 1] to bytes, interleaved into out[3 u + c]:
// 255 c rounded half to even (the conversion's default rounding, as jnp.round) and clipped
// to [0, 255] (the same as clipping first: both ends are integers). With ``spill`` the
// bytes after them, up to a whole vector, may be overwritten (the caller writes them
// later): one plain store instead of a masked one.
inline void StoreRGB(vf r, vf g, vf b, int64_t n, bool spill, uint8_t* out) {
#if defined(__AVX512VBMI__) && defined(__AVX512BW__)
  // round, then saturate to u16 and to u8 with two packs: 128-bit lane i of the result
  // holds r, g, b of pixels 4i .. 4i+3 (four bytes each, then four zeros); one byte
  // permutation interleaves them
  const __m512i ri = _mm512_cvtps_epi32((__m512)(r * 255.0f)), gi = _mm512_cvtps_epi32((__m512)(g * 255.0f));
  const __m512i bi = _mm512_cvtps_epi32((__m512)(b * 255.0f));
  const __m512i packed = _mm512_packus_epi16(_mm512_packus_epi32(ri, gi), _mm512_packus_epi32(bi, _mm512_setzero_si512()));
  alignas(64) static const uint8_t kOrder[64] = {  // out[3 u + c] = packed[16 (u / 4) + 4 c + u % 4]
      0,  4,  8,  1,  5,  9,  2,  6,  10, 3,  7,  11, 16, 20, 24, 17, 21, 25, 18, 22, 26, 19, 23, 27,
      32, 36, 40, 33, 37, 41, 34, 38, 42, 35, 39, 43, 48, 52, 56, 49, 53, 57, 50, 54, 58, 51, 55, 59};
  const __m512i bytes = _mm512_permutexvar_epi8(_mm512_load_si512(kOrder), packed);
  if (spill) {
    _mm512_storeu_si512(out, bytes);
  } else {
    _mm512_mask_storeu_epi8(out, (__mmask64)((1ull << (3 * n)) - 1), bytes);
  }
#elif defined(__AVX2__)
  // the same packs per 128-bit lane (pixels 4i .. 4i+3 in lane i), then a byte shuffle
  // within each lane puts its 12 bytes first
  const __m256i ri = _mm256_cvtps_epi32((__m256)(r * 255.0f)), gi = _mm256_cvtps_epi32((__m256)(g * 255.0f));
  const __m256i bi = _mm256_cvtps_epi32((__m256)(b * 255.0f));
  const __m256i packed = _mm256_packus_epi16(_mm256_packus_epi32(ri, gi), _mm256_packus_epi32(bi, _mm256_setzero_si256()));
  const __m256i order = _mm256_setr_epi8(0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11, -1, -1, -1, -1,
                                         0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11, -1, -1, -1, -1);
  const __m256i bytes = _mm256_shuffle_epi8(packed, order);
  alignas(32) uint8_t lanes[32];
  _mm256_store_si256(reinterpret_cast<__m256i*>(lanes), bytes);
  if (n == kLanes && spill) {
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out), _mm256_castsi256_si128(bytes));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out + 12), _mm256_extracti128_si256(bytes, 1));
  } else {
    const int64_t first = std::min<int64_t>(n, 4);
    std::memcpy(out, lanes, 3 * first);
    if (n > 4) std::memcpy(out + 12, lanes + 16, 3 * (n - 4));
  }
#else
  (void)spill;
  const vf* channels[3] = {&r, &g, &b};
  for (int c = 0; c < 3; ++c) {
    const vf x = Min(Max(*channels[c] * 255.0f, Splat(0.0f)), Splat(255.0f));
    for (int64_t u = 0; u < n; ++u) out[3 * u + c] = static_cast<uint8_t>(std::nearbyint(x[u]));
  }
#endif
}

// Entry and exit of origin + t direction through [lo, hi] (the Python form's _slab; a ray
// parallel to the slab is inside for all t or for none).
inline void Slab(vf origin, vf direction, float lo, float hi, vf* near, vf* far) {
  const float inf = std::numeric_limits<float>::infinity();
  const vi parallel = Abs(direction) < 1e-12f;
  const vf safe = Select(parallel, Splat(1.0f), direction);
  const vf t1 = (lo - origin) / safe, t2 = (hi - origin) / safe;
  const vi inside = (origin >= lo) & (origin <= hi);
  *near = Select(parallel, Select(inside, Splat(-inf), Splat(inf)), Min(t1, t2));
  *far = Select(parallel, Select(inside, Splat(inf), Splat(-inf)), Max(t1, t2));
}

// ------------------------------------------------------------------ geometry
// b_k (envs/maze3d_geometry.boundary) for k >= 0, and the interval holding x (interval_index).
inline vf Boundary(vi k, float period, float gap) {
  return ToFloat(k >> 1) * period - gap * ToFloat(1 - (k & 1));
}
inline int32_t IntervalIndex(float x, int32_t rooms, float period, float room) {
  const float q = std::floor(x / period);
  const float rem = x - q * period;
  const int32_t k = 2 * static_cast<int32_t>(q) + 1 + (rem >= room ? 1 : 0);
  return std::clamp<int32_t>(k, 0, 2 * rooms);
}

// Per-frame scratch of one task: the layout as int32, the camera's x_u and the per-column
// quantities padded to whole vectors (the padding zero), the per-row ones.
struct Lines {
  Lines(int64_t n, int64_t W, int64_t H)
      : n(n), W(W), H(H), Wp((W + kLanes - 1) / kLanes * kLanes), Hp((H + kLanes - 1) / kLanes * kLanes), wall_map(n * n),
        xc(Wp, 0.0f), t_wall(Wp), dx(Wp), dy(Wp), wall_r(Wp), wall_g(Wp), wall_b(Wp), col_near(Wp), col_far(Wp),
        box_side(Wp), fog_near(Wp), yc(Hp, -1.0f), t_plane(Hp), fog_plane(Hp), bzn(Hp), bzf(Hp), fog_bzn(Hp) {}
  int64_t n, W, H, Wp, Hp;
  std::vector<int32_t> wall_map;
  std::vector<float> xc, t_wall, dx, dy, wall_r, wall_g, wall_b, col_near, col_far, box_side, fog_near;
  std::vector<float> yc, t_plane, fog_plane, bzn, bzf, fog_bzn;
};

// The first wall boundary crossed by kLanes 2D rays (px, py) + t (dx, dy) (the Python
// form's cast_rays: from the camera's cell, into the x- or y-neighbour whose boundary comes
// first; a lane's values frozen once it enters a wall cell; at most 4R steps).
struct Hits {
  vf t;
  vi side, kx, ky;
};
inline Hits Walk(const int32_t* walls, int32_t n, float px, float py, vf dx, vf dy, float period, float room,
                 float gap) {
  const int32_t rooms = (n - 1) / 2;
  const float inf = std::numeric_limits<float>::infinity();
  const vi pos_x = dx > 0.0f, pos_y = dy > 0.0f;
  const vi step_x = SelectI(pos_x, SplatI(1), SplatI(-1)), step_y = SelectI(pos_y, SplatI(1), SplatI(-1));
  const vi inf_x = !(Abs(dx) > 1e-12f), inf_y = !(Abs(dy) > 1e-12f);
  const vf inv_x = Select(inf_x, Splat(inf), 1.0f / Select(inf_x, Splat(1.0f), dx));
  const vf inv_y = Select(inf_y, Splat(inf), 1.0f / Select(inf_y, Splat(1.0f), dy));
  // the next crossing along an axis; pos is -1 / 0, so k - pos is the boundary's index
  auto crossing = [&](vi k, vi pos, float origin, vf inv, vi never) {
    return Select(never, Splat(inf), (Boundary(k - pos, period, gap) - origin) * inv);
  };
  Hits h{vf{}, vi{}, SplatI(IntervalIndex(px, rooms, period, room)), SplatI(IntervalIndex(py, rooms, period, room))};
  vf tx = crossing(h.kx, pos_x, px, inv_x, inf_x), ty = crossing(h.ky, pos_y, py, inv_y, inf_y);
  vi hit = vi{};
  const vi lo = SplatI(0), hi = SplatI(n - 1);
  for (int32_t i = 0; i < 4 * rooms && !All(hit); ++i) {
    const vi go_x = tx < ty, moving = ~hit;
    const vi mx = moving & go_x, my = moving & ~go_x;
    h.kx = SelectI(mx, SelectI(h.kx + step_x < lo, lo, SelectI(h.kx + step_x > hi, hi, h.kx + step_x)), h.kx);
    h.ky = SelectI(my, SelectI(h.ky + step_y < lo, lo, SelectI(h.ky + step_y > hi, hi, h.ky + step_y)), h.ky);
    h.t = Select(moving, Select(go_x, tx, ty), h.t);
    h.side = SelectI(moving, SelectI(go_x, SplatI(0), SplatI(1)), h.side);
    tx = Select(mx, crossing(h.kx, pos_x, px, inv_x, inf_x), tx);
    ty = Select(my, crossing(h.ky, pos_y, py, inv_y, inf_y), ty);
    hit |= Gather(walls, h.ky * n + h.kx) != 0;
  }
  return h;
}

// ------------------------------------------------------------------ one frame
void Pixels(const Problem& p, float px, float py, float cam_h, float wall_h, const Lines& l, uint8_t* rgb,
            float* depth);

void RenderFrame(const Problem& p, int64_t f, Lines& l) {
  const Shading& s = p.s;
  const int64_t W = p.W, H = p.H;
  const int32_t n = static_cast<int32_t>(p.n);
  const bool* walls = p.walls + f * p.n * p.n;
  for (int64_t c = 0; c < p.n * p.n; ++c) l.wall_map[c] = walls[c];
  const float* fr = p.frame + f * kFrameFields;
  const float* cam = p.camera + f * (W + H);
  const float px = fr[0], py = fr[1], cos = fr[2], sin = fr[3], tx = fr[4], ty = fr[5];
  const float room = fr[6], gap = fr[7], wall_h = fr[8], cam_h = fr[9], half = fr[10] / 2.0f;
  const float period = room + gap;
  std::memcpy(l.xc.data(), cam, W * sizeof(float));
  std::memcpy(l.yc.data(), cam + W, H * sizeof(float));

  for (int64_t u0 = 0; u0 < l.Wp; u0 += kLanes) {  // columns
    const vf xu = Load(&l.xc[u0]);
    const vf dx = cos - xu * sin, dy = sin + xu * cos;
    const Hits h = Walk(l.wall_map.data(), n, px, py, dx, dy, period, room, gap);
    const vi x_side = h.side == 0;
    const vi face = 2 * h.side + (SelectI(x_side, dx > 0.0f, dy > 0.0f) & 1);
    const vu id = Hash(__builtin_convertvector((h.ky * n + h.kx) * 4 + face, vu));
    const vf along = Select(x_side, py + h.t * dy, px + h.t * dx);
    const vf panel = Select(Parity(Floor(along / s.panel_width)) == 0.0f, Splat(1.0f), Splat(s.panel_contrast));
    const vf light = Select(x_side, Splat(s.x_face_light), Splat(s.y_face_light));
    const vf column = panel * light * Fog(s, h.t);
    Store(&l.t_wall[u0], h.t);
    Store(&l.dx[u0], dx);
    Store(&l.dy[u0], dy);
    for (int k = 0; k < kLanes; ++k) {
      const float* colour = p.palette + 3 * static_cast<int64_t>(id[k] % static_cast<uint32_t>(p.colours));
      l.wall_r[u0 + k] = colour[0] * column[k];
      l.wall_g[u0 + k] = colour[1] * column[k];
      l.wall_b[u0 + k] = colour[2] * column[k];
    }
    vf bxn, bxf, byn, byf;
    Slab(Splat(px), dx, tx - half, tx + half, &bxn, &bxf);
    Slab(Splat(py), dy, ty - half, ty + half, &byn, &byf);
    const vf near = Max(bxn, byn);
    Store(&l.col_near[u0], near);
    Store(&l.col_far[u0], Min(bxf, byf));
    Store(&l.box_side[u0], Select(bxn > byn, Splat(s.x_face_light), Splat(s.y_face_light)));
    Store(&l.fog_near[u0], Fog(s, near));
  }
  const float inf = std::numeric_limits<float>::infinity();
  for (int64_t v0 = 0; v0 < l.Hp; v0 += kLanes) {  // rows
    const vf y = Load(&l.yc[v0]);
    const vi down = y < 0.0f, level = y == 0.0f;
    const vf safe = Select(level, Splat(1.0f), y);
    const vf t = Select(level, Splat(inf), Select(down, cam_h / -safe, (wall_h - cam_h) / safe));
    Store(&l.t_plane[v0], t);
    Store(&l.fog_plane[v0], Fog(s, t));
    vf bzn, bzf;
    Slab(Splat(cam_h), y, 0.0f, 2.0f * half, &bzn, &bzf);
    Store(&l.bzn[v0], bzn);
    Store(&l.bzf[v0], bzf);
    Store(&l.fog_bzn[v0], Fog(s, bzn));
  }
  Pixels(p, px, py, cam_h, wall_h, l, p.rgb + f * H * W * 3, p.depth + f * H * W);
}

// The pixel pass of RenderFrame: for each row, kLanes columns at a time (the padding
// columns' pixels are not written).
void Pixels(const Problem& p, float px, float py, float cam_h, float wall_h, const Lines& l, uint8_t* rgb,
            float* depth) {
  const int64_t W = p.W, H = p.H;
  const Shading& s = p.s;
  const vf stripe_from = Splat(s.stripe_from), stripe_to = Splat(s.stripe_to), stripe_light = Splat(s.stripe_light);
  const vf base_h = Splat(s.baseboard_height), base_light = Splat(s.baseboard_light), box_top = Splat(s.box_top_light);
  const vf one = Splat(1.0f);
  // x / tile is x * (1 / tile), exactly, when the tile is a power of two (a multiply
  // instead of a divide per pixel and axis); else the division itself.
  int exponent;
  const bool power_of_two = std::frexp(s.floor_tile, &exponent) == 0.5f;
  const vf per_tile = Splat(1.0f / s.floor_tile), tile = Splat(s.floor_tile);
  // the blocks of columns whose rays pass through the box's x-y square
  bool box_columns[kMaxBlocks];
  for (int64_t u0 = 0, j = 0; u0 < W; u0 += kLanes, ++j) {
    const vi through = Load(&l.col_near[u0]) <= Load(&l.col_far[u0]);
    box_columns[j] = !All(~through);
  }
  for (int64_t v = 0; v < H; ++v) {
    const float yv = l.yc[v];
    const bool down = yv < 0;
    const vf y = Splat(yv), t_plane = Splat(l.t_plane[v]), bzn = Splat(l.bzn[v]), bzf = Splat(l.bzf[v]);
    const vf fog_bzn = Splat(l.fog_bzn[v]);
    const float* plane_rgb = down ? s.floor_rgb : s.ceiling_rgb;
    const vf pr = Splat(plane_rgb[0] * l.fog_plane[v]), pg = Splat(plane_rgb[1] * l.fog_plane[v]);
    const vf pb = Splat(plane_rgb[2] * l.fog_plane[v]);
    const bool box_row = l.bzn[v] <= l.bzf[v];  // the row's rays pass the box's heights
    for (int64_t u0 = 0, j = 0; u0 < W; u0 += kLanes, ++j) {
      const vf t_wall = Load(&l.t_wall[u0]);
      const vf height = cam_h + t_wall * y;
      const vi sees_wall = (height >= 0.0f) & (height <= wall_h);
      vf d = Select(sees_wall, t_wall, t_plane);
      vi sees_box = vi{};
      vf col_near = vf{};
      if (box_row && box_columns[j]) {
        col_near = Load(&l.col_near[u0]);
        const vf t_enter = Max(col_near, bzn), t_exit = Min(Load(&l.col_far[u0]), bzf);
        sees_box = (t_enter <= t_exit) & (t_enter > 0.0f) & (t_enter < d);
        d = Select(sees_box, t_enter, d);
      }
      vf band = Select((height >= stripe_from) & (height <= stripe_to), stripe_light, one);
      band = Select(height < base_h, base_light, band);
      vf shade = one;  // a ceiling pixel's: x * 1 is x
      if (down) {
        const vf fx = px + t_plane * Load(&l.dx[u0]), fy = py + t_plane * Load(&l.dy[u0]);
        const vf qx = power_of_two ? fx * per_tile : fx / tile, qy = power_of_two ? fy * per_tile : fy / tile;
        shade = s.checker_base + s.checker_step * Parity(Floor(qx) + Floor(qy));
      }
      vf r = Select(sees_wall, band * Load(&l.wall_r[u0]), pr * shade);
      vf g = Select(sees_wall, band * Load(&l.wall_g[u0]), pg * shade);
      vf b = Select(sees_wall, band * Load(&l.wall_b[u0]), pb * shade);
      if (!All(~sees_box)) {
        const vf box = Select(bzn > col_near, box_top, Load(&l.box_side[u0]));
        const vf box_light = box * Min(Load(&l.fog_near[u0]), fog_bzn);
        r = Select(sees_box, s.box_rgb[0] * box_light, r);
        g = Select(sees_box, s.box_rgb[1] * box_light, g);
        b = Select(sees_box, s.box_rgb[2] * box_light, b);
      }
      const int64_t m = std::min<int64_t>(kLanes, W - u0);
      if (m == kLanes) {
        Store(depth + v * W + u0, d);
      } else {
        std::memcpy(depth + v * W + u0, &d, m * sizeof(float));
      }
      // the pixels after these are written later in this frame, unless these are its last
      const int64_t at = (v * W + u0) * 3;
      StoreRGB(r, g, b, m, at + 64 <= H * W * 3, rgb + at);
    }
  }
}

ffi::Error Render(ffi::ThreadPool pool, ffi::Buffer<ffi::PRED> walls, ffi::Buffer<ffi::F32> frame,
                  ffi::Buffer<ffi::F32> camera, ffi::Span<const float> palette, ffi::Span<const float> shading,
                  ffi::ResultBuffer<ffi::U8> rgb, ffi::ResultBuffer<ffi::F32> depth) {
  auto wd = walls.dimensions(), fd = frame.dimensions(), cd = camera.dimensions(), od = depth->dimensions();
  if (wd.size() < 2 || fd.size() == 0 || cd.size() == 0 || od.size() < 2 || wd[wd.size() - 1] != wd[wd.size() - 2] ||
      wd[wd.size() - 1] % 2 != 1 || fd[fd.size() - 1] != kFrameFields)
    return ffi::Error::InvalidArgument("maze3d_render: walls (..., n, n) with n odd, frame (..., 11)");
  Problem p;
  p.n = wd[wd.size() - 1];
  p.H = od[od.size() - 2];
  p.W = od[od.size() - 1];
  p.B = frame.element_count() / kFrameFields;
  if (walls.element_count() != p.B * p.n * p.n || camera.element_count() != p.B * (p.W + p.H) ||
      depth->element_count() != p.B * p.H * p.W || rgb->element_count() != 3 * p.B * p.H * p.W ||
      p.W > kMaxBlocks * kLanes || palette.size() % 3 != 0 || palette.size() == 0 ||
      static_cast<int64_t>(shading.size()) != kShadingFields)
    return ffi::Error::InvalidArgument("maze3d_render: inconsistent batch, image size, palette or shading");
  p.walls = walls.typed_data();
  p.frame = frame.typed_data();
  p.camera = camera.typed_data();
  p.palette = palette.begin();
  p.colours = static_cast<int64_t>(palette.size() / 3);
  std::memcpy(&p.s, shading.begin(), sizeof(Shading));
  p.rgb = rgb->typed_data();
  p.depth = depth->typed_data();
  const int64_t tasks = (p.B + kFramesPerTask - 1) / kFramesPerTask;
  ForEachBlock(pool, tasks, [p](int64_t j) {
    // each thread's scratch, kept from call to call while the sizes stay the same
    thread_local std::unique_ptr<Lines> lines;
    if (!lines || lines->n != p.n || lines->W != p.W || lines->H != p.H) lines = std::make_unique<Lines>(p.n, p.W, p.H);
    for (int64_t f = j * kFramesPerTask; f < std::min(p.B, (j + 1) * kFramesPerTask); ++f) RenderFrame(p, f, *lines);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanMaze3DRender, Render,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // walls
                                  .Arg<ffi::Buffer<ffi::F32>>()   // frame
                                  .Arg<ffi::Buffer<ffi::F32>>()   // camera
                                  .Attr<ffi::Span<const float>>("palette")
                                  .Attr<ffi::Span<const float>>("shading")
                                  .Ret<ffi::Buffer<ffi::U8>>()    // rgb
                                  .Ret<ffi::Buffer<ffi::F32>>());  // depth
