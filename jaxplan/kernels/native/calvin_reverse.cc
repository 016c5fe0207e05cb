// Reverse pass of CALVIN's 2D backup on XLA:CPU, as an XLA FFI custom call.
//
// One call backpropagates through L backups of the K-loop (last first), whose stored
// inputs are two arrays, early and Vs (one or more segments of the loop: early's backups
// ran first; either may be empty), for the "dense" kind with O = O' = 1 and no legality
// mask (see jaxplan/kernels/_engine.py, whose XLA form computes the same quantities).
// Per backup, from its stored input V and the cotangent gV of its output V' = max_a Q_a:
//
//     Q_a(s)     = R_a(s) + coef_a(s) N_a(s),  N_a(s) = sum_d P(a, d) V(s + d),
//                  coef = gamma * A (0 for the terminal action, whose N is 0)
//     idx(s)     = first argmax_a Q_a(s)       (lowest index on ties, as the forward)
//     dQ(a, s)   = [idx(s) = a] gV(s)
//     accR(a, s) += dQ(a, s)
//     accG(a, s) += dQ(a, s) N_a(s)
//     gsel(s)    = gV(s) coef(idx(s), s)
//     accP(a, d) += sum_s [idx(s) = a] gsel(s) V(s + d)     (kept per batch lane)
//     gV_in(s')  = sum_d P(idx(s' - d), d) gsel(s' - d)      (the new carried gV)
//
// Layout is batch-last, (..., H, W, B), as everywhere in the engine. Every batch lane is
// independent (the motion kernel is shared or per lane), so the work is split into
// blocks of kLanes lanes, each run through all L backups with its own cache-resident
// scratch, and the blocks are spread over XLA's intra-op thread pool. A block's lanes
// are one machine vector (GCC vector extensions): 16 with AVX-512, 8 otherwise. A
// 16-lane vector on an AVX2 machine (two registers each) makes the reverse pass far
// slower than 8 lanes: the run-time permute of a two-register vector and the spills of
// the per-offset arrays. The one-hot
// structure of dQ is used through per-lane selects, and for a shared kernel with at most
// 8 kLanes actions the chosen action's weights are one permute per offset and table of
// kLanes actions. Per backup there are two passes over the cells: the first recomputes Q
// (all actions' N at once, offsets outermost, so the multiply-add chains are
// independent) and its argmax and does everything but accP, the second accP in register
// blocks of actions by offsets (the terminal action skipped: it has no kernel). A last
// terminal action (CALVIN's "done") is skipped in N and the permutes too: its coef is 0,
// so its gsel is 0. Scratch is aligned to the cache line, and reward, coef, accR and
// accG are cell-major (a cell's 4 A vectors contiguous), so that a cell's loads are
// aligned and contiguous; a one-action-at-a-time, plane-major, unaligned form is slower,
// the more so for 5x5 kernels (kernel-speed's calvin-2d and calvin-2d-5x5 settings time
// this pass: `jaxplan bench kernel-speed`).
// Each lane's arithmetic is the same whatever the segment lengths, so both memory
// strategies, which call this per segment or once, give the same numbers.

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "common.h"

namespace {

using namespace jaxplan_native;

constexpr int kMaxActions = 64;  // VIN runs its 40 q channels as actions
constexpr int kMaxOffsets = 49;  // kernels up to 7x7
constexpr int kTables = 8;       // permute tables for a shared kernel: up to 8 kLanes actions

// Accumulators: gV (H, W, B), accR and accG (A, H, W, B), accP (A, D, B), in/out.
struct Problem : Accumulators {
  int64_t L, H, W, B, A, D, Bm, kh, kw, terminal;  // terminal: action without successor, or -1
  int64_t L0;           // backups [0, L0) have their inputs in early, [L0, L) in vs
  const float* early;   // (L0, H, W, B)
  const float* vs;      // (L - L0, H, W, B)
  const float* reward;  // (A, H, W, B)
  const float* motion;  // (A, D, Bm)
  const float* coef;    // (A, H, W, B)
};

// The stored input of backup i (of the call's L, in the order they ran).
inline const float* Input(const Problem& p, int64_t i) {
  return i < p.L0 ? p.early + i * p.H * p.W * p.B : p.vs + (i - p.L0) * p.H * p.W * p.B;
}

// The (A, H W, B) maps reward, coef, accR, accG of lanes [b0, b0 + n) into / out of one
// cell-major block: field k of action a at cell s is at ((s A + a) 4 + k) kLanes, so a
// cell's 4 A vectors are contiguous (one stream for the prefetchers, not 4 A planes).
constexpr int64_t kFields = 4;  // reward, coef, accR, accG
void GatherCells(const float* src, int64_t A, int64_t HW, int64_t B, int64_t b0, int64_t n, int64_t k, float* dst) {
  for (int64_t a = 0; a < A; ++a)
    for (int64_t s = 0; s < HW; ++s) {
      float* d = dst + ((s * A + a) * kFields + k) * kLanes;
      std::memcpy(d, src + (a * HW + s) * B + b0, n * sizeof(float));
      for (int64_t l = n; l < kLanes; ++l) d[l] = 0.0f;
    }
}
void ScatterCells(const float* src, int64_t A, int64_t HW, int64_t B, int64_t b0, int64_t n, int64_t k, float* dst) {
  for (int64_t a = 0; a < A; ++a)
    for (int64_t s = 0; s < HW; ++s)
      std::memcpy(dst + (a * HW + s) * B + b0, src + ((s * A + a) * kFields + k) * kLanes, n * sizeof(float));
}

// Register blocking of the motion-kernel cotangent: kGA actions by kGD offsets of sums,
// their kGA selected cotangents and one window value must fit the vector registers (16
// with AVX2, 32 with AVX-512) or the sums spill.
struct Block {
  int64_t actions, offsets;
};
constexpr Block Blocking(int64_t kD) {
#if defined(__AVX512F__)
  return kD % 9 == 0 ? Block{2, 9} : kD % 5 == 0 ? Block{4, 5} : Block{8, 1};
#else
  return kD % 3 == 0 ? Block{2, 3} : kD % 5 == 0 ? Block{2, 5} : Block{4, 1};
#endif
}

// accP(a, d) += sum_s [idx(s) = a] gsel(s) V(s + d) for offsets [d0, d0 + kGD), kGA of
// the actions acts[0 .. na) at a time.
template <int64_t kGA, int64_t kGD>
void MotionGradBlock(const float* vp, const int32_t* ix, const float* gsel, float* acc_p, const int64_t* acts,
                     int64_t na, int64_t d0, int64_t D, int64_t H, int64_t W, int64_t Wp, const int64_t* off) {
  const vf zero = {};
  for (int64_t k = 0; k < na; k += kGA) {
    int32_t a[kGA];
    vf s[kGA][kGD];
    for (int64_t j = 0; j < kGA; ++j) {
      a[j] = k + j < na ? int32_t(acts[k + j]) : -2;  // -2: no lane matches, sums stay 0
      for (int64_t e = 0; e < kGD; ++e) s[j][e] = a[j] >= 0 ? Load(acc_p + (a[j] * D + d0 + e) * kLanes) : zero;
    }
    for (int64_t h = 0; h < H; ++h) {
      for (int64_t w = 0; w < W; ++w) {
        const int64_t c = h * W + w;
        const float* win = vp + (h * Wp + w) * kLanes;
        const vi idx = LoadI(ix + c * kLanes);
        const vf gs = Load(gsel + c * kLanes);
        vf g[kGA];
        for (int64_t j = 0; j < kGA; ++j) g[j] = idx == a[j] ? gs : zero;
        for (int64_t e = 0; e < kGD; ++e) {
          const vf x = Load(win + off[d0 + e]);
          for (int64_t j = 0; j < kGA; ++j) s[j][e] += g[j] * x;
        }
      }
    }
    for (int64_t j = 0; j < kGA; ++j)
      if (a[j] >= 0)
        for (int64_t e = 0; e < kGD; ++e) Store(acc_p + (a[j] * D + d0 + e) * kLanes, s[j][e]);
  }
}

// Lanes [b0, b0 + n), n <= kLanes, of the problem through all L backups. kA, kD > 0:
// the action and offset counts as compile-time constants (the common shapes, whose
// loops then unroll and keep their vectors in registers); 0: read from the problem.
template <int64_t kA, int64_t kD, bool kLastTerminal>
void RunBlock(const Problem& p, int64_t b0, int64_t n) {
  const int64_t H = p.H, W = p.W, B = p.B;
  const int64_t A = kA ? kA : p.A, D = kD ? kD : p.D;
  const int64_t ph = p.kh / 2, pw = p.kw / 2;
  const int64_t Wp = W + 2 * pw, HWp = (H + 2 * ph) * Wp;
  const int64_t HW = H * W;
  // only vp's zero border is read before it is written: the rest is gathered or filled
  Scratch<float> vp(HWp * kLanes, true);  // padded V of this backup (zero borders)
  Scratch<float> gp(HWp * kLanes, false);  // padded cotangent of its input (zeroed per backup)
  Scratch<float> v(HW * kLanes, false), g(HW * kLanes, false), gsel(HW * kLanes, false);
  Scratch<int32_t> ix(HW * kLanes, false);  // the chosen actions
  Scratch<float> cells(HW * A * kFields * kLanes, false);  // reward, coef, accR, accG (GatherCells)
  Scratch<float> acc_p(A * D * kLanes, false), P(A * D * kLanes, false);
  Gather(p.gV, HW, B, b0, n, 0.0f, g.data());
  GatherCells(p.reward, A, HW, B, b0, n, 0, cells.data());
  GatherCells(p.coef, A, HW, B, b0, n, 1, cells.data());
  GatherCells(p.accR, A, HW, B, b0, n, 2, cells.data());
  GatherCells(p.accG, A, HW, B, b0, n, 3, cells.data());
  Gather(p.accP, A * D, B, b0, n, 0.0f, acc_p.data());
  // shared kernel: per offset d and table j, a vector holding P(j kLanes + l, d) in lane l
  // (for the permutes); otherwise P(a, d) per lane
#if defined(__clang__)
  const bool shared = false;  // __builtin_shuffle (a run-time permute) is GCC's
#else
  const bool shared = p.Bm == 1 && A <= kTables * kLanes;
#endif
  // actions [0, AQ) have a kernel: a last terminal action needs neither its N (0) nor its
  // weights (its coef is 0, so its gsel is 0 and it scatters nothing)
  const int64_t AQ = kLastTerminal ? A - 1 : A;
  const int64_t tables = shared ? (AQ + kLanes - 1) / kLanes : 0;
  {  // Q reads P as full vectors (memory operands of its multiply-adds)
    if (p.Bm == 1) {
      for (int64_t k = 0; k < A * D; ++k)
        for (int64_t l = 0; l < kLanes; ++l) P[k * kLanes + l] = p.motion[k];
    } else {
      Gather(p.motion, A * D, B, b0, n, 0.0f, P.data());
    }
  }
  vf table[kTables][kMaxOffsets];
  for (int64_t j = 0; j < kTables; ++j)
    for (int64_t d = 0; d < D; ++d)
      for (int64_t l = 0; l < kLanes; ++l) {
        const int64_t a = j * kLanes + l;
        table[j][d][l] = j < tables && a < A ? p.motion[a * D + d] : 0.0f;
      }
  int64_t off[kMaxOffsets];  // window offsets in the padded maps
  for (int64_t d = 0; d < D; ++d) off[d] = ((d / p.kw) * Wp + d % p.kw) * kLanes;

  for (int64_t i = p.L - 1; i >= 0; --i) {
    Gather(Input(p, i), HW, B, b0, n, 0.0f, v.data());
    const float* next = i > 0 ? Input(p, i - 1) + b0 : nullptr;  // the next backup's input
    for (int64_t h = 0; h < H; ++h)
      std::memcpy(&vp[((h + ph) * Wp + pw) * kLanes], &v[h * W * kLanes], W * kLanes * sizeof(float));
    std::fill(gp.begin(), gp.end(), 0.0f);

    for (int64_t h = 0; h < H; ++h) {
      for (int64_t w = 0; w < W; ++w) {
        const int64_t s = h * W + w;
        const float* win = vp.data() + (h * Wp + w) * kLanes;  // window origin
        float* gwin = gp.data() + (h * Wp + w) * kLanes;
        const vf gv = Load(&g[s * kLanes]);
        const vf zero = {};
        vf wd[kMaxOffsets];
        if (next) __builtin_prefetch(next + s * B);  // strided: fetch early
        // Q_a = R_a + coef_a N_a and its first argmax (strict >: the lowest index on ties,
        // as the forward's first_argmax), with N and coef at the chosen action
        // N_a, each summed over d in order. With the action count known at compile time
        // (and a few actions), all actions at once, offsets outermost: A independent
        // multiply-add chains in registers. Otherwise an action at a time from the window
        // in registers (A sums would live in memory).
        vf nacc[kA ? kA : kMaxActions];
        if (kA) {
          for (int64_t a = 0; a < AQ; ++a) nacc[a] = zero;
          for (int64_t d = 0; d < D; ++d) {
            const vf x = Load(win + off[d]);
            for (int64_t a = 0; a < AQ; ++a) nacc[a] += Load(&P[(a * D + d) * kLanes]) * x;
          }
        } else {
          vf vd[kMaxOffsets];
          for (int64_t d = 0; d < D; ++d) vd[d] = Load(win + off[d]);
          for (int64_t a = 0; a < AQ; ++a) {
            vf na = zero;
            for (int64_t d = 0; d < D; ++d) na += Load(&P[(a * D + d) * kLanes]) * vd[d];
            nacc[a] = na;
          }
        }
        vf best = zero, nv = zero, c = zero;
        vi idx = {};
        for (int64_t a = 0; a < A; ++a) {
          const vf ra = Load(&cells[((s * A + a) * kFields + 0) * kLanes]);
          const vf ca = Load(&cells[((s * A + a) * kFields + 1) * kLanes]);
          vf na = zero, q = ra;
          if (a != p.terminal) {
            na = nacc[a];
            q = ra + ca * na;
          }
          if (a == 0) {
            best = q, nv = na, c = ca;
            continue;
          }
          const vi take = q > best;
          best = take ? q : best;
          nv = take ? na : nv;
          c = take ? ca : c;
          idx = take ? int32_t(a) : idx;
        }
        std::memcpy(&ix[s * kLanes], &idx, sizeof idx);
        vi m[kMaxActions];
        for (int64_t a = 0; a < A; ++a) m[a] = idx == int32_t(a);
        // the chosen action's kernel weights
        if (shared) {  // one permute per offset and table (indices are taken mod kLanes)
#if !defined(__clang__)
          for (int64_t d = 0; d < D; ++d) wd[d] = __builtin_shuffle(table[0][d], idx);
          for (int64_t j = 1; j < tables; ++j) {
            const vi hi = idx >= int32_t(j * kLanes);
            for (int64_t d = 0; d < D; ++d) wd[d] = hi ? __builtin_shuffle(table[j][d], idx) : wd[d];
          }
#endif
        } else {
          for (int64_t d = 0; d < D; ++d) wd[d] = zero;
          for (int64_t a = 0; a < A; ++a) {
            const float* Pa = &P[a * D * kLanes];
            for (int64_t d = 0; d < D; ++d) wd[d] = m[a] ? Load(Pa + d * kLanes) : wd[d];
          }
        }
        const vf gs = gv * c;
        const vf gn = gv * nv;
        // accR, accG at the chosen action (the terminal action's accG gains only zeros: its N is 0)
        for (int64_t a = 0; a < A; ++a) {
          float* r = &cells[((s * A + a) * kFields + 2) * kLanes];
          float* q = &cells[((s * A + a) * kFields + 3) * kLanes];
          Store(r, Load(r) + (m[a] ? gv : zero));
          if (a != p.terminal) Store(q, Load(q) + (m[a] ? gn : zero));
        }
        // transpose of N: scatter gsel through the chosen kernel
        for (int64_t d = 0; d < D; ++d) Store(gwin + off[d], Load(gwin + off[d]) + wd[d] * gs);
        Store(&gsel[s * kLanes], gs);
      }
    }
    // motion-kernel cotangent in register blocks of kGA actions by kGD offsets, each block
    // one pass over the cells with its sums in registers (the terminal action's is never
    // read: its kernel has no successor). Every (a, d) sum runs over the cells in the same
    // order whatever the blocking.
    int64_t acts[kMaxActions], na = 0;
    for (int64_t a = 0; a < A; ++a)
      if (a != p.terminal) acts[na++] = a;
    constexpr int64_t kGA = Blocking(kD).actions, kGD = Blocking(kD).offsets;
    int64_t d0 = 0;
    for (; d0 + kGD <= D; d0 += kGD) MotionGradBlock<kGA, kGD>(vp.data(), ix.data(), gsel.data(), acc_p.data(), acts, na, d0, D, H, W, Wp, off);
    for (; d0 < D; ++d0) MotionGradBlock<kGA, 1>(vp.data(), ix.data(), gsel.data(), acc_p.data(), acts, na, d0, D, H, W, Wp, off);
    for (int64_t h = 0; h < H; ++h)
      std::memcpy(&g[h * W * kLanes], &gp[((h + ph) * Wp + pw) * kLanes], W * kLanes * sizeof(float));
  }

  Scatter(g.data(), HW, B, b0, n, p.gV);
  ScatterCells(cells.data(), A, HW, B, b0, n, 2, p.accR);
  ScatterCells(cells.data(), A, HW, B, b0, n, 3, p.accG);
  Scatter(acc_p.data(), A * D, B, b0, n, p.accP);
}

// Block j of the problem: lanes [j kLanes, (j + 1) kLanes), the last one maybe partial.
void RunBlockIndex(const Problem& p, int64_t j) {
  const int64_t b0 = j * kLanes, n = std::min<int64_t>(kLanes, p.B - b0);
  const bool last = p.terminal == p.A - 1;  // CALVIN's "done" action
  if (p.A == 9 && p.D == 9) return last ? RunBlock<9, 9, true>(p, b0, n) : RunBlock<9, 9, false>(p, b0, n);
  if (p.A == 9 && p.D == 25) return last ? RunBlock<9, 25, true>(p, b0, n) : RunBlock<9, 25, false>(p, b0, n);
  last ? RunBlock<0, 0, true>(p, b0, n) : RunBlock<0, 0, false>(p, b0, n);
}

ffi::Error Reverse(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> early, ffi::Buffer<ffi::F32> vs, ffi::Buffer<ffi::F32> reward,
                   ffi::Buffer<ffi::F32> motion, ffi::Buffer<ffi::F32> coef,
                   ffi::Buffer<ffi::F32> gv_in, ffi::Buffer<ffi::F32> accr_in,
                   ffi::Buffer<ffi::F32> accg_in, ffi::Buffer<ffi::F32> accp_in, int64_t kh,
                   int64_t kw, int64_t terminal, ffi::ResultBuffer<ffi::F32> gv_out,
                   ffi::ResultBuffer<ffi::F32> accr_out, ffi::ResultBuffer<ffi::F32> accg_out,
                   ffi::ResultBuffer<ffi::F32> accp_out) {
  auto vd = vs.dimensions();
  auto ed = early.dimensions();
  auto md = motion.dimensions();
  if (vd.size() != 4 || ed.size() != 4 || md.size() != 3 || reward.dimensions().size() != 4 ||
      ed[1] != vd[1] || ed[2] != vd[2] || ed[3] != vd[3])
    return ffi::Error::InvalidArgument("calvin_reverse_2d: early and Vs (L, H, W, B), motion (A, D, Bm)");
  Problem p;
  p.L0 = ed[0];
  p.L = ed[0] + vd[0];
  p.H = vd[1];
  p.W = vd[2];
  p.B = vd[3];
  p.A = md[0];
  p.D = md[1];
  p.Bm = md[2];
  p.kh = kh;
  p.kw = kw;
  p.terminal = terminal;
  if (p.A > kMaxActions || p.D != kh * kw || p.D > kMaxOffsets || (p.Bm != 1 && p.Bm != p.B))
    return ffi::Error::InvalidArgument("calvin_reverse_2d: unsupported kernel or action count");
  p.early = early.typed_data();
  p.vs = vs.typed_data();
  p.reward = reward.typed_data();
  p.motion = motion.typed_data();
  p.coef = coef.typed_data();
  static_cast<Accumulators&>(p) = StartAccumulators(gv_in, accr_in, accg_in, accp_in, gv_out, accr_out, accg_out, accp_out);
  return RunLaneBlocks(pool, p, RunBlockIndex);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanCalvinReverse2D, Reverse,
                              BindAccumulators(ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // early Vs
                                  .Arg<ffi::Buffer<ffi::F32>>()  // Vs
                                  .Arg<ffi::Buffer<ffi::F32>>()  // reward
                                  .Arg<ffi::Buffer<ffi::F32>>()  // motion
                                  .Arg<ffi::Buffer<ffi::F32>>()  // coef
                                  ));
