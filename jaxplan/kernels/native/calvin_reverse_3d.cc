// Reverse pass of CALVIN's embodied (3D) backup on XLA:CPU, as an XLA FFI custom call.
//
// States are (o, s): an orientation and a cell; the motion kernel is shared by the batch,
// P(o', d | a, o) over O' = O orientations and D = kh kw offsets. One call
// backpropagates through L backups of the K-loop (last first), whose stored inputs and
// choices are in two groups, early and vs (one or more segments of the loop: early's
// backups ran first; either may be empty). The forward (jaxplan/kernels/_engine.py)
// stores, per backup, its input V, the first argmax idx(o, s) of its Q and the chosen
// action's N_sel(o, s) = N_idx(o, s); from those and the cotangent gV of the output
// V' = max_a Q_a:
//
//     dQ(a, o, s)  = [idx(o, s) = a] gV(o, s)
//     accR(a, o, s) += dQ(a, o, s)
//     accG(a, o, s) += dQ(a, o, s) N_sel(o, s)
//     gsel(o, s)   = gV(o, s) coef(idx(o, s), o, s)     coef = gamma * A (0 for the terminal action)
//     accP(a, o, o', d) += sum_s [idx(o, s) = a] gsel(o, s) V(o', s + d)   (kept per batch lane)
//     gV_in(o', s') = sum_{o, d} P(o', d | idx(o, s' - d), o) gsel(o, s' - d)   (the new carried gV)
//
// the quantities of the engine's XLA form (_reverse), which recomputes idx and N instead.
// Layout is batch-last, (..., H, W, B); every batch lane is independent, so the work is
// split into blocks of kLanes lanes (one machine vector, common.h), each run through all
// L backups in its own scratch, and the blocks are spread over XLA's intra-op thread
// pool. Per backup there are three passes over the states:
// - the chosen action's coef (a chain of selects), gsel, accR and accG, with coef, accR
//   and accG state-major (a state's A vectors contiguous: one stream, not 3 A planes);
// - gV_in "pull"-style: per output cell, the O' sums in registers, and per term the
//   chosen action's weight picked by one permute of a table vector of (o, o', d) by the
//   chosen actions idx(o, s' - d). With at most 4 actions with a kernel (CALVIN's 4
//   moves, its "done" last) the permute is an in-lane one of a table that repeats the 4
//   weights per 128 bits (Pick4), which runs at twice the rate of the lane-crossing one
//   of up to kLanes actions (Pick) on the AMD Zen 3 this was written on;
// - accP one lane at a time, from V transposed (per cell and lane its O' orientations
//   contiguous: a row of 8 is one 8-float vector): the cells of each (orientation, lane)
//   grouped by their chosen action, each group's D x O' sums in registers. Masked per
//   action instead, with the batch lanes as the vector, it costs the A-fold: a
//   multiply-add per action with a kernel for every term.
// Each lane's arithmetic is the same whatever the segment lengths, so both memory
// strategies, which call this per segment or once, give the same numbers.

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "common.h"

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace {

using namespace jaxplan_native;

constexpr int kMaxOrientations = 16;
constexpr int kMaxOffsets = 49;  // kernels up to 7x7
constexpr int kMaxActions = kLanes;  // one permute table

// Accumulators: gV (O, H, W, B), accR and accG (A, O, H, W, B), accP (A, O, O', D, B), in/out.
struct Problem : Accumulators {
  int64_t L, H, W, B, A, O, D, kh, kw, terminal;  // terminal: action without successor, or -1
  int64_t L0;                  // backups [0, L0) have their inputs in early_*, [L0, L) in vs_*
  const float* early_v;        // (L0, O, H, W, B) inputs V
  const int8_t* early_ix;      // (L0, O, H, W, B) chosen actions
  const float* early_n;        // (L0, O, H, W, B) chosen actions' N
  const float* vs_v;           // (L - L0, O, H, W, B)
  const int8_t* vs_ix;
  const float* vs_n;
  const float* coef;           // (A, O, H, W, B)
  const float* motion;         // (A, O, O', D), zero for the terminal action
};

template <typename T>
inline const T* Stored(const Problem& p, const T* early, const T* vs, int64_t i) {
  const int64_t size = p.O * p.H * p.W * p.B;
  return i < p.L0 ? early + i * size : vs + (i - p.L0) * size;
}

// The (A, O H W, B) maps coef, accR, accG of lanes [b0, b0 + n) into / out of one
// state-major block: field k of action a at state c is at ((c A + a) 3 + k) kLanes.
constexpr int64_t kFields = 3;  // coef, accR, accG
void GatherStates(const float* src, int64_t A, int64_t S, int64_t B, int64_t b0, int64_t n, int64_t k, float* dst) {
  for (int64_t a = 0; a < A; ++a)
    for (int64_t c = 0; c < S; ++c) {
      float* d = dst + ((c * A + a) * kFields + k) * kLanes;
      std::memcpy(d, src + (a * S + c) * B + b0, n * sizeof(float));
      for (int64_t l = n; l < kLanes; ++l) d[l] = 0.0f;
    }
}
void ScatterStates(const float* src, int64_t A, int64_t S, int64_t B, int64_t b0, int64_t n, int64_t k, float* dst) {
  for (int64_t a = 0; a < A; ++a)
    for (int64_t c = 0; c < S; ++c)
      std::memcpy(dst + (a * S + c) * B + b0, src + ((c * A + a) * kFields + k) * kLanes, n * sizeof(float));
}

// table[lane] for each lane's index (indices are < kLanes).
inline vf Pick(vf table, vi idx) {
#if defined(__clang__)
  vf out;
  for (int l = 0; l < kLanes; ++l) out[l] = table[idx[l]];
  return out;
#else
  return __builtin_shuffle(table, idx);
#endif
}

// Whether Pick4 can pick the chosen actions' weights: the actions with a kernel are
// among the first 4 (at most 4, and a terminal action, if any, last), so that an in-lane
// permute of a table repeating 4 weights per 128 bits finds them. A lane that chose an
// action without kernel gets some finite weight, multiplied by its gsel of 0.
inline bool InLaneTable(int64_t A, int64_t terminal) {
#if defined(__AVX__)
  return A <= 4 || (A == 5 && terminal == 4);
#else
  return false;
#endif
}

// table[idx mod 4 + 4 (lane / 4)] for each lane: an in-lane permute (vpermilps), which
// XLA's CPU targets run at twice the rate of the lane-crossing one of Pick.
inline vf Pick4(vf table, vi idx) {
#if defined(__AVX512F__)
  return (vf)_mm512_permutevar_ps((__m512)table, (__m512i)idx);
#elif defined(__AVX__)
  return (vf)_mm256_permutevar_ps((__m256)table, (__m256i)idx);
#else
  return Pick(table, idx);
#endif
}


// Eight floats, one row of a state's orientations in the transposed V (any kLanes).
typedef float vf8 __attribute__((vector_size(32)));
inline vf8 Load8(const float* p) {
  vf8 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void Store8(float* p, vf8 v) { std::memcpy(p, &v, sizeof v); }

// Whether the V of a block goes into vt by 8x8 transposes in registers (8 orientations,
// 8 full lanes), else element by element.
template <int64_t kO>
constexpr bool Transposed8(int64_t n) {
#if defined(__clang__)
  return false;  // Transpose8's two-vector __builtin_shuffle is GCC's
#else
  return kO == 8 && kLanes == 8 && n == kLanes;
#endif
}

// dst[l 8 + k] = src[k stride + l] for k, l < 8: the 8 orientations of 8 lanes of a cell
// (rows stride apart) into lane-major rows of 8 orientations.
inline void Transpose8(const float* src, int64_t stride, float* dst) {
#if !defined(__clang__)
  vf8 r[8];
  for (int k = 0; k < 8; ++k) r[k] = Load8(src + k * stride);
  typedef int32_t vi8 __attribute__((vector_size(32)));
  const vi8 lo = {0, 8, 1, 9, 4, 12, 5, 13}, hi = {2, 10, 3, 11, 6, 14, 7, 15};
  const vi8 q0 = {0, 1, 8, 9, 4, 5, 12, 13}, q1 = {2, 3, 10, 11, 6, 7, 14, 15};
  const vi8 h0 = {0, 1, 2, 3, 8, 9, 10, 11}, h1 = {4, 5, 6, 7, 12, 13, 14, 15};
  vf8 t[8], u[8];
  for (int k = 0; k < 4; ++k) {
    t[2 * k] = __builtin_shuffle(r[2 * k], r[2 * k + 1], lo);
    t[2 * k + 1] = __builtin_shuffle(r[2 * k], r[2 * k + 1], hi);
  }
  for (int k = 0; k < 2; ++k) {  // from rows 4k .. 4k + 3
    u[4 * k + 0] = __builtin_shuffle(t[4 * k], t[4 * k + 2], q0);
    u[4 * k + 1] = __builtin_shuffle(t[4 * k], t[4 * k + 2], q1);
    u[4 * k + 2] = __builtin_shuffle(t[4 * k + 1], t[4 * k + 3], q0);
    u[4 * k + 3] = __builtin_shuffle(t[4 * k + 1], t[4 * k + 3], q1);
  }
  for (int k = 0; k < 4; ++k) {
    Store8(dst + k * 8, __builtin_shuffle(u[k], u[4 + k], h0));
    Store8(dst + (k + 4) * 8, __builtin_shuffle(u[k], u[4 + k], h1));
  }
#endif
}

// accP(a, o, ., d) of one lane, o' innermost (acc: D O' floats), += sum over the cells
// of `cells` (padded window origins) of g(cell) V(., cell + d), V transposed (vt: per
// padded cell and lane, its O' orientations contiguous). kO = 8: a row of O' is one vf8.
template <int64_t kO, int64_t kD>
void MotionGradCells(float* acc, const float* vt, const float* gl, const int16_t* cells, int64_t count, int64_t O,
                     int64_t D, const int64_t* offc) {
  if constexpr (kO == 8 && kD > 0) {
    vf8 s[kD];
    for (int64_t d = 0; d < kD; ++d) s[d] = Load8(acc + d * 8);
    for (int64_t i = 0; i < count; ++i) {
      const int64_t c = cells[i];
      const float g = gl[c * kLanes];
      const float* x = vt + c * kLanes * 8;
      for (int64_t d = 0; d < kD; ++d) s[d] += g * Load8(x + offc[d]);
    }
    for (int64_t d = 0; d < kD; ++d) Store8(acc + d * 8, s[d]);
  } else {
    for (int64_t i = 0; i < count; ++i) {
      const int64_t c = cells[i];
      const float g = gl[c * kLanes];
      const float* x = vt + c * kLanes * O;
      for (int64_t d = 0; d < D; ++d)
        for (int64_t q = 0; q < O; ++q) acc[d * O + q] += g * x[offc[d] + q];
    }
  }
}

// Lanes [b0, b0 + n), n <= kLanes, of the problem through all L backups. kA, kO, kD > 0:
// the action, orientation and offset counts as compile-time constants (the common
// shapes, whose loops then unroll and keep their vectors in registers); 0: read from the
// problem.
template <int64_t kA, int64_t kO, int64_t kD, bool kIn4>
void RunBlock(const Problem& p, int64_t b0, int64_t n) {
  const int64_t H = p.H, W = p.W, B = p.B;
  const int64_t A = kA ? kA : p.A, O = kO ? kO : p.O, D = kD ? kD : p.D;
  const int64_t ph = p.kh / 2, pw = p.kw / 2;
  const int64_t Wp = W + 2 * pw, HWp = (H + 2 * ph) * Wp;
  const int64_t HW = H * W, S = O * HW;
  const vf zero = {};
  // padded maps: their zero borders are never written (interiors are, every backup)
  Scratch<float> vt(HWp * kLanes * O, true);    // V of this backup, transposed: (cell, lane, o')
  Scratch<float> gp(O * HWp * kLanes, true);    // gsel of this backup
  Scratch<int32_t> ip(O * HWp * kLanes, true);  // its chosen actions
  Scratch<float> g(S * kLanes, false), nsel(S * kLanes, false);
  Scratch<float> states(S * A * kFields * kLanes, false);  // coef, accR, accG (GatherStates)
  // accP per lane, (lane, a, o, d, o'): a lane's sums of one (a, o) are D O' contiguous floats
  Scratch<float> acc_t(kLanes * A * O * D * O, true);
  Gather(p.gV, S, B, b0, n, 0.0f, g.data());
  GatherStates(p.coef, A, S, B, b0, n, 0, states.data());
  GatherStates(p.accR, A, S, B, b0, n, 1, states.data());
  GatherStates(p.accG, A, S, B, b0, n, 2, states.data());
  for (int64_t a = 0; a < A; ++a)
    for (int64_t o = 0; o < O; ++o)
      for (int64_t q = 0; q < O; ++q)
        for (int64_t d = 0; d < D; ++d)
          for (int64_t l = 0; l < n; ++l)
            acc_t[(((l * A + a) * O + o) * D + d) * O + q] = p.accP[(((a * O + o) * O + q) * D + d) * B + b0 + l];
  // per (o, o', d) a vector holding P(o', d | l, o) in lane l (zero past A), for Pick
  Scratch<float> table(O * O * D * kLanes, true);
  for (int64_t a = 0; a < A; ++a)
    for (int64_t o = 0; o < O; ++o)
      for (int64_t q = 0; q < O; ++q)
        for (int64_t d = 0; d < D; ++d)
          for (int64_t l = a; l < kLanes && (!kIn4 || a < 4); l += kIn4 ? 4 : kLanes)  // kIn4: every 4th lane
            table[((o * O + q) * D + d) * kLanes + l] = p.motion[((a * O + o) * O + q) * D + d];
  int64_t poff[kMaxOffsets], offc[kMaxOffsets];  // pull offsets in the padded maps; window offsets in vt
  for (int64_t d = 0; d < D; ++d) {
    const int64_t i = d / p.kw, j = d % p.kw;
    poff[d] = ((p.kh - 1 - i) * Wp + (p.kw - 1 - j)) * kLanes;
    offc[d] = (i * Wp + j) * kLanes * O;
  }
  // per lane and action, the cells (padded window origins) where the lane chose it
  Scratch<int16_t> cells(kLanes * A * HW, false);
  int32_t count[kLanes * kMaxActions];

  for (int64_t i = p.L - 1; i >= 0; --i) {
    const float* v_i = Stored(p, p.early_v, p.vs_v, i);
    const int8_t* ix_i = Stored(p, p.early_ix, p.vs_ix, i);
    Gather(Stored(p, p.early_n, p.vs_n, i), S, B, b0, n, 0.0f, nsel.data());
    for (int64_t o = 0; o < O; ++o)
      for (int64_t h = 0; h < H; ++h) {
        const int64_t row = (o * H + h) * W;
        const int64_t prow = o * HWp + (h + ph) * Wp + pw;
        if (!Transposed8<kO>(n))
          for (int64_t w = 0; w < W; ++w) {  // transposed: lane-major, o' innermost
            const float* src = v_i + (row + w) * B + b0;
            float* dst = &vt[((h + ph) * Wp + pw + w) * kLanes * O + o];
            for (int64_t l = 0; l < n; ++l) dst[l * O] = src[l];
          }
        for (int64_t w = 0; w < W; ++w) {
          int32_t* dst = &ip[(prow + w) * kLanes];
          const int8_t* src = ix_i + (row + w) * B + b0;
          if (n == kLanes) {  // one load and widening conversion
            typedef int8_t vi8 __attribute__((vector_size(kLanes)));
            vi8 narrow;
            std::memcpy(&narrow, src, kLanes);
            const vi wide = __builtin_convertvector(narrow, vi);
            std::memcpy(dst, &wide, sizeof wide);
          } else {
            for (int64_t l = 0; l < n; ++l) dst[l] = src[l];
            for (int64_t l = n; l < kLanes; ++l) dst[l] = 0;
          }
        }
      }

    if (Transposed8<kO>(n))
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; ++w)
          Transpose8(v_i + (h * W + w) * B + b0, H * W * B, &vt[((h + ph) * Wp + pw + w) * kLanes * O]);

    // the next backup's stored arrays are read with a stride of B lanes: fetch them early
    const float* next_v = i > 0 ? Stored(p, p.early_v, p.vs_v, i - 1) + b0 : nullptr;
    const int8_t* next_ix = i > 0 ? Stored(p, p.early_ix, p.vs_ix, i - 1) + b0 : nullptr;
    const float* next_n = i > 0 ? Stored(p, p.early_n, p.vs_n, i - 1) + b0 : nullptr;

    // pass 1: gsel, accR, accG
    for (int64_t o = 0; o < O; ++o)
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; ++w) {
          const int64_t c = (o * H + h) * W + w;
          if (next_v) {
            __builtin_prefetch(next_v + c * B);
            __builtin_prefetch(next_ix + c * B);
            __builtin_prefetch(next_n + c * B);
          }
          const int64_t pc = (o * HWp + (h + ph) * Wp + pw + w) * kLanes;
          const vi idx = LoadI(&ip[pc]);
          const vf gv = Load(&g[c * kLanes]);
          const vf gn = gv * Load(&nsel[c * kLanes]);
          float* st = &states[c * A * kFields * kLanes];
          vf cs = zero;
          for (int64_t a = 0; a < A; ++a) {
            const vi m = idx == int32_t(a);
            cs = m ? Load(st + (a * kFields + 0) * kLanes) : cs;
            float* r = st + (a * kFields + 1) * kLanes;
            float* q = st + (a * kFields + 2) * kLanes;
            Store(r, Load(r) + (m ? gv : zero));
            Store(q, Load(q) + (m ? gn : zero));
          }
          Store(&gp[pc], gv * cs);
        }

    // pass 2: gV_in(o', s') = sum_{o, d} P(o', d | idx(o, s' - d), o) gsel(o, s' - d)
    for (int64_t h = 0; h < H; ++h)
      for (int64_t w = 0; w < W; ++w) {
        vf acc[kO ? kO : kMaxOrientations];
        for (int64_t q = 0; q < O; ++q) acc[q] = zero;
        for (int64_t o = 0; o < O; ++o) {
          const int64_t base = (o * HWp + h * Wp + w) * kLanes;
          const float* tab = &table[o * O * D * kLanes];
          for (int64_t d = 0; d < D; ++d) {
            const vi idx = LoadI(&ip[base + poff[d]]);
            const vf gs = Load(&gp[base + poff[d]]);
            for (int64_t q = 0; q < O; ++q) acc[q] += (kIn4 ? Pick4(Load(tab + (q * D + d) * kLanes), idx) : Pick(Load(tab + (q * D + d) * kLanes), idx)) * gs;
          }
        }
        for (int64_t q = 0; q < O; ++q) Store(&g[((q * H + h) * W + w) * kLanes], acc[q]);
      }

    // pass 3: accP, per orientation and lane, cell by cell in the order of the cells
    // grouped by the chosen action: a group's D O' sums stay in registers
    for (int64_t o = 0; o < O; ++o) {
      // the lanes interleaved: consecutive counts are different lanes' (no chain through memory)
      for (int64_t k = 0; k < kLanes * A; ++k) count[k] = 0;
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; ++w) {
          const int64_t c = h * Wp + w;  // window origin of cell (h, w)
          const int32_t* ic = &ip[(o * HWp + c + ph * Wp + pw) * kLanes];
          for (int64_t l = 0; l < kLanes; ++l) {
            const int64_t k = l * A + ic[l];
            cells[k * HW + count[k]++] = int16_t(c);
          }
        }
      for (int64_t l = 0; l < n; ++l) {
        const float* gl = &gp[(o * HWp + ph * Wp + pw) * kLanes + l];  // gsel of lane l at origin 0
        for (int64_t a = 0; a < A; ++a)
          if (a != p.terminal && count[l * A + a])
            MotionGradCells<kO, kD>(&acc_t[((l * A + a) * O + o) * D * O], vt.data() + l * O, gl,
                                    &cells[(l * A + a) * HW], count[l * A + a], O, D, offc);
      }
    }
  }

  Scatter(g.data(), S, B, b0, n, p.gV);
  ScatterStates(states.data(), A, S, B, b0, n, 1, p.accR);
  ScatterStates(states.data(), A, S, B, b0, n, 2, p.accG);
  for (int64_t a = 0; a < A; ++a)
    for (int64_t o = 0; o < O; ++o)
      for (int64_t q = 0; q < O; ++q)
        for (int64_t d = 0; d < D; ++d)
          for (int64_t l = 0; l < n; ++l)
            p.accP[(((a * O + o) * O + q) * D + d) * B + b0 + l] = acc_t[(((l * A + a) * O + o) * D + d) * O + q];
}

// Block j of the problem: lanes [j kLanes, (j + 1) kLanes), the last one maybe partial.
void RunBlockIndex(const Problem& p, int64_t j) {
  const int64_t b0 = j * kLanes, n = std::min<int64_t>(kLanes, p.B - b0);
  const bool in4 = InLaneTable(p.A, p.terminal);
  if (p.A == 5 && p.O == 8 && p.D == 9 && in4) return RunBlock<5, 8, 9, true>(p, b0, n);  // CALVIN embodied, 3x3
  in4 ? RunBlock<0, 0, 0, true>(p, b0, n) : RunBlock<0, 0, 0, false>(p, b0, n);
}

bool SameDims(ffi::Span<const int64_t> a, ffi::Span<const int64_t> b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin());
}

ffi::Error Reverse3D(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> early_v, ffi::Buffer<ffi::S8> early_ix,
                     ffi::Buffer<ffi::F32> early_n, ffi::Buffer<ffi::F32> vs_v, ffi::Buffer<ffi::S8> vs_ix,
                     ffi::Buffer<ffi::F32> vs_n, ffi::Buffer<ffi::F32> coef, ffi::Buffer<ffi::F32> motion,
                     ffi::Buffer<ffi::F32> gv_in, ffi::Buffer<ffi::F32> accr_in, ffi::Buffer<ffi::F32> accg_in,
                     ffi::Buffer<ffi::F32> accp_in, int64_t kh, int64_t kw, int64_t terminal,
                     ffi::ResultBuffer<ffi::F32> gv_out, ffi::ResultBuffer<ffi::F32> accr_out,
                     ffi::ResultBuffer<ffi::F32> accg_out, ffi::ResultBuffer<ffi::F32> accp_out) {
  auto vd = vs_v.dimensions();
  auto ed = early_v.dimensions();
  auto md = motion.dimensions();
  if (vd.size() != 5 || ed.size() != 5 || md.size() != 4 || !SameDims(vs_ix.dimensions(), vd) ||
      !SameDims(vs_n.dimensions(), vd) || !SameDims(early_ix.dimensions(), ed) || !SameDims(early_n.dimensions(), ed) ||
      ed[1] != vd[1] || ed[2] != vd[2] || ed[3] != vd[3] || ed[4] != vd[4])
    return ffi::Error::InvalidArgument("calvin_reverse_3d: early and vs (L, O, H, W, B), motion (A, O, O', D)");
  Problem p;
  p.L0 = ed[0];
  p.L = ed[0] + vd[0];
  p.O = vd[1];
  p.H = vd[2];
  p.W = vd[3];
  p.B = vd[4];
  p.A = md[0];
  p.D = md[3];
  p.kh = kh;
  p.kw = kw;
  p.terminal = terminal;
  if (p.A > kMaxActions || p.O > kMaxOrientations || (p.H + p.kh) * (p.W + p.kw) > 32767 || md[1] != p.O || md[2] != p.O || p.D != kh * kw ||
      p.D > kMaxOffsets || coef.element_count() != p.A * p.O * p.H * p.W * p.B)
    return ffi::Error::InvalidArgument("calvin_reverse_3d: unsupported kernel, orientation or action count");
  p.early_v = early_v.typed_data();
  p.early_ix = early_ix.typed_data();
  p.early_n = early_n.typed_data();
  p.vs_v = vs_v.typed_data();
  p.vs_ix = vs_ix.typed_data();
  p.vs_n = vs_n.typed_data();
  p.coef = coef.typed_data();
  p.motion = motion.typed_data();
  static_cast<Accumulators&>(p) = StartAccumulators(gv_in, accr_in, accg_in, accp_in, gv_out, accr_out, accg_out, accp_out);
  return RunLaneBlocks(pool, p, RunBlockIndex);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanCalvinReverse3D, Reverse3D,
                              BindAccumulators(ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // early V
                                  .Arg<ffi::Buffer<ffi::S8>>()   // early idx
                                  .Arg<ffi::Buffer<ffi::F32>>()  // early N_sel
                                  .Arg<ffi::Buffer<ffi::F32>>()  // V
                                  .Arg<ffi::Buffer<ffi::S8>>()   // idx
                                  .Arg<ffi::Buffer<ffi::F32>>()  // N_sel
                                  .Arg<ffi::Buffer<ffi::F32>>()  // coef
                                  .Arg<ffi::Buffer<ffi::F32>>()  // motion
                                  ));
