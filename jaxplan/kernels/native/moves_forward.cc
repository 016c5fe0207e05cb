// Forward K-loop of the fixed-move ("moves" kind) 2D backup on XLA:CPU, as an XLA FFI
// custom call: the plain grid backup of ``plain_value_iteration[_batched]`` (kernel-speed's
// ``plain-9``) when it is not differentiated.
//
// One call runs L backups from V (H, W, B) (see jaxplan/kernels/_engine.py, whose XLA
// form computes the same numbers, bit for bit):
//
//     N_a(s)  = V(s + d_a)          (zero outside the map; none for a move without one)
//     Q_a(s)  = R_a(s) + coef_a(s) N_a(s)   (one fused multiply-add, as XLA:CPU forms it;
//               Q_a = R_a for a move without successor),  coef = gamma * availability
//     Q_a(s)  = -inf where the move is not legal
//     V'(s)   = max_a Q_a(s)        (a chain of "q > best ? q : best", first action first)
//
// XLA runs each backup as a pass over the whole batch, so at batch 1024 its maps (V and
// the legality mask: 2 MB) live in L3 and every backup streams them. Here each block of
// kLanes lanes (common.h) runs all L backups in scratch that fits the first cache
// levels (at 15x15 with 9 moves and 8 lanes: two padded V of 9 KB and a 16 KB mask),
// ping-ponging between two padded value maps whose zero borders are never written; per
// 8 cells and action it is one load of the neighbour, one multiply-add, one
// sign-extending load of the mask bytes, one blend and one max. R and coef are held per
// action and lane when they do not vary over the map, else per cell (cell-major, a
// cell's A vectors contiguous). This beats XLA's loop from a few lanes on, but not with
// one useful lane in a block (batch 1), where _engine keeps XLA's loop
// (NATIVE_MOVES_MIN_BATCH; kernel-speed's plain-9 setting times both:
// `jaxplan bench kernel-speed`).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#include <immintrin.h>

#include "common.h"

namespace {

using namespace jaxplan_native;

constexpr int kMaxMoves = 64;

// q where the lane's mask byte (0 / -1) is set, else -inf: one sign-extending load and one
// blend on the sign bit. (GCC's generic __builtin_convertvector of a byte vector goes
// through the integer registers, and its "m ? q : ninf" compares m with zero first: with
// both, the backup is slower than XLA's.)
inline vf Legal(const int8_t* m, vf q, vf ninf) {
#if defined(__AVX512F__)
  const __m512i w = _mm512_cvtepi8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(m)));
  return (vf)_mm512_mask_blend_ps(_mm512_cmplt_epi32_mask(w, _mm512_setzero_si512()), (__m512)ninf, (__m512)q);
#elif defined(__AVX2__)
  const __m256i w = _mm256_cvtepi8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(m)));
  return (vf)_mm256_blendv_ps((__m256)ninf, (__m256)q, _mm256_castsi256_ps(w));
#else
  vf out;
  for (int l = 0; l < kLanes; ++l) out[l] = m[l] ? q[l] : ninf[l];
  return out;
#endif
}

// a * b + c in one rounding, the multiply-add XLA:CPU (LLVM, FMA contraction allowed)
// emits for r + coef * n.
inline vf Fma(vf a, vf b, vf c) {
#if defined(__AVX512F__)
  return (vf)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
#elif defined(__FMA__)
  return (vf)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c);
#else
  return a * b + c;  // no FMA unit: XLA's form is the same two roundings
#endif
}

struct Problem {
  int64_t L, H, W, B, A;
  bool cell_reward, cell_coef;  // maps vary over the cells (A, H, W, B), or (A, 1, 1, B)
  const float* v0;              // (H, W, B)
  const float* reward;          // (A, H, W, B) or (A, 1, 1, B)
  const float* coef;            // likewise
  const bool* legal;            // (A, H, W, B)
  int64_t has[kMaxMoves], dr[kMaxMoves], dc[kMaxMoves];
  int64_t ph, pw;               // padding: the largest |dr|, |dc|
  float* out;                   // (H, W, B)
};

// Field a of cell s of an (A, HW or 1, B) map, lanes [b0, b0 + n), into (cells, A, kLanes).
void GatherByCell(const float* src, int64_t A, int64_t cells, int64_t B, int64_t b0, int64_t n, float* dst) {
  for (int64_t s = 0; s < cells; ++s)
    for (int64_t a = 0; a < A; ++a) Gather(src + (a * cells + s) * B, 1, B, b0, n, 0.0f, dst + (s * A + a) * kLanes);
}

// kA > 0: the action count as a compile-time constant, and with kStay >= 0 the one action
// without successor (the grid's "done"), so that the loop over actions unrolls without
// branches; kA = 0: both read from the problem.
template <int64_t kA, int64_t kStay, bool kCellR, bool kCellC>
void RunBlock(const Problem& p, int64_t b0, int64_t n) {
  const int64_t H = p.H, W = p.W, B = p.B, HW = H * W;
  const int64_t A = kA ? kA : p.A;
  const int64_t Wp = W + 2 * p.pw, HWp = (H + 2 * p.ph) * Wp;
  Scratch<float> va(HWp * kLanes, true), vb_(HWp * kLanes, true);  // zero borders, never written
  Scratch<int8_t> legal(HW * A * kLanes, false);                     // (cells, A, kLanes), 0 / -1
  Scratch<float> rw((kCellR ? HW : 1) * A * kLanes, false), cf((kCellC ? HW : 1) * A * kLanes, false);
  GatherByCell(p.reward, A, kCellR ? HW : 1, B, b0, n, rw.data());
  GatherByCell(p.coef, A, kCellC ? HW : 1, B, b0, n, cf.data());
  for (int64_t s = 0; s < HW; ++s)
    for (int64_t a = 0; a < A; ++a) {
      int8_t* d = legal.data() + (s * A + a) * kLanes;
      Gather(reinterpret_cast<const int8_t*>(p.legal + (a * HW + s) * B), 1, B, b0, n, int8_t(0), d);
      for (int64_t l = 0; l < kLanes; ++l) d[l] = -d[l];  // bool 0 / 1 -> 0 / -1
    }
  for (int64_t h = 0; h < H; ++h)  // row h into the padded map's interior
    Gather(p.v0 + h * W * B, W, B, b0, n, 0.0f, va.data() + ((h + p.ph) * Wp + p.pw) * kLanes);
  int64_t off[kMaxMoves];
  bool has[kMaxMoves];
  for (int64_t a = 0; a < A; ++a) {
    has[a] = p.has[a] != 0;
    off[a] = (p.dr[a] * Wp + p.dc[a]) * kLanes;
  }
  const vf ninf = vf{} - std::numeric_limits<float>::infinity();
  float* vin = va.data();
  float* vout = vb_.data();
  for (int64_t i = 0; i < p.L; ++i) {
    for (int64_t h = 0; h < H; ++h) {
      for (int64_t w = 0; w < W; ++w) {
        const int64_t s = h * W + w;
        const int64_t c = (h + p.ph) * Wp + w + p.pw;
        const float* here = vin + c * kLanes;
        const int8_t* lg = legal.data() + s * A * kLanes;
        const float* r = rw.data() + (kCellR ? s : 0) * A * kLanes;
        const float* k = cf.data() + (kCellC ? s : 0) * A * kLanes;
        vf best;
        for (int64_t a = 0; a < A; ++a) {
          vf q = Load(r + a * kLanes);
          if (kA ? a != kStay : has[a]) q = Fma(Load(k + a * kLanes), Load(here + off[a]), q);
          q = Legal(lg + a * kLanes, q, ninf);
          best = a == 0 ? q : (q > best ? q : best);
        }
        Store(vout + c * kLanes, best);
      }
    }
    std::swap(vin, vout);
  }
  for (int64_t h = 0; h < H; ++h)
    Scatter(vin + ((h + p.ph) * Wp + p.pw) * kLanes, W, B, b0, n, p.out + h * W * B);
}

template <int64_t kA, int64_t kStay>
void RunBlockOf(const Problem& p, int64_t b0, int64_t n) {
  const bool r = p.cell_reward, c = p.cell_coef;
  if (r) return c ? RunBlock<kA, kStay, true, true>(p, b0, n) : RunBlock<kA, kStay, true, false>(p, b0, n);
  c ? RunBlock<kA, kStay, false, true>(p, b0, n) : RunBlock<kA, kStay, false, false>(p, b0, n);
}

// Whether the problem's moves are the grid's: 9 actions, the last without successor.
bool GridPattern(const Problem& p) {
  if (p.A != 9) return false;
  for (int64_t a = 0; a < 9; ++a)
    if ((p.has[a] != 0) != (a != 8)) return false;
  return true;
}

void RunBlockIndex(const Problem& p, int64_t j) {
  const int64_t b0 = j * kLanes, n = std::min<int64_t>(kLanes, p.B - b0);
  if (GridPattern(p)) return RunBlockOf<9, 8>(p, b0, n);
  RunBlockOf<0, -1>(p, b0, n);
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> v0, ffi::Buffer<ffi::F32> reward,
                   ffi::Buffer<ffi::F32> coef, ffi::Buffer<ffi::PRED> legal, int64_t iterations,
                   ffi::Span<const int64_t> moves, ffi::ResultBuffer<ffi::F32> out) {
  auto vd = v0.dimensions(), rd = reward.dimensions(), cd = coef.dimensions(), ld = legal.dimensions();
  if (vd.size() != 3 || rd.size() != 4 || cd.size() != 4 || ld.size() != 4)
    return ffi::Error::InvalidArgument("moves_forward_2d: V (H, W, B), reward, coef, legal (A, H, W, B)");
  Problem p;
  p.H = vd[0];
  p.W = vd[1];
  p.B = vd[2];
  p.A = ld[0];
  p.L = iterations;
  auto cells = [&](decltype(rd) d, bool* cell) {
    if (d[0] != p.A || d[3] != p.B) return false;
    *cell = d[1] != 1 || d[2] != 1;
    return !*cell || (d[1] == p.H && d[2] == p.W);
  };
  if (ld[1] != p.H || ld[2] != p.W || ld[3] != p.B || !cells(rd, &p.cell_reward) || !cells(cd, &p.cell_coef) ||
      p.A > kMaxMoves || static_cast<int64_t>(moves.size()) != 3 * p.A || p.L < 0)
    return ffi::Error::InvalidArgument("moves_forward_2d: inconsistent shapes or move table");
  p.ph = p.pw = 0;
  for (int64_t a = 0; a < p.A; ++a) {
    p.has[a] = moves[3 * a];
    p.dr[a] = moves[3 * a + 1];
    p.dc[a] = moves[3 * a + 2];
    if (p.has[a]) {
      p.ph = std::max<int64_t>(p.ph, std::abs(p.dr[a]));
      p.pw = std::max<int64_t>(p.pw, std::abs(p.dc[a]));
    }
  }
  p.v0 = v0.typed_data();
  p.reward = reward.typed_data();
  p.coef = coef.typed_data();
  p.legal = legal.typed_data();
  p.out = out->typed_data();
  if (p.L == 0) {
    std::memcpy(p.out, p.v0, v0.element_count() * sizeof(float));
    return ffi::Error::Success();
  }
  ForEachBlock(pool, (p.B + kLanes - 1) / kLanes, [p](int64_t j) { RunBlockIndex(p, j); });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanMovesForward2D, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // V0
                                  .Arg<ffi::Buffer<ffi::F32>>()   // reward
                                  .Arg<ffi::Buffer<ffi::F32>>()   // coef
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // legal
                                  .Attr<int64_t>("iterations")
                                  .Attr<ffi::Span<const int64_t>>("moves")
                                  .Ret<ffi::Buffer<ffi::F32>>());
