// What the native CPU kernels share: lane blocks of the batch-last layout, their vector
// type, cache-line-aligned scratch, and the spreading of blocks over XLA's intra-op
// thread pool.
//
// Every kernel here works on maps (..., B) whose last axis is the batch, and every batch
// lane is independent, so a call is split into blocks of kLanes lanes: one machine vector
// (GCC/Clang vector extensions), 16 lanes with AVX-512 and 8 otherwise. Each block is
// gathered into its own scratch, run through all of the call's backups there, and
// scattered back.

#ifndef JAXPLAN_NATIVE_COMMON_H_
#define JAXPLAN_NATIVE_COMMON_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <memory>
#include <new>
#include <thread>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace jaxplan_native {

#if defined(__AVX512F__)
constexpr int kLanes = 16;
#else
constexpr int kLanes = 8;
#endif

// One vector of kLanes batch lanes (one AVX-512 or one AVX2 register), and its integer
// and mask twin.
typedef float vf __attribute__((vector_size(4 * kLanes)));
typedef int32_t vi __attribute__((vector_size(4 * kLanes)));

inline vf Load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void Store(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
inline vi LoadI(const int32_t* p) {
  vi v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

// Strided (…, B) lanes [b0, b0 + n) into / out of a contiguous (…, kLanes) block; lanes
// past n are filled with `fill` on the way in and dropped on the way out.
template <typename T>
void Gather(const T* src, int64_t rows, int64_t B, int64_t b0, int64_t n, T fill, T* dst) {
  if (n == kLanes) {  // fixed-size copies: inlined vector moves
    for (int64_t r = 0; r < rows; ++r) std::memcpy(dst + r * kLanes, src + r * B + b0, kLanes * sizeof(T));
    return;
  }
  for (int64_t r = 0; r < rows; ++r) {
    std::memcpy(dst + r * kLanes, src + r * B + b0, n * sizeof(T));
    for (int64_t l = n; l < kLanes; ++l) dst[r * kLanes + l] = fill;
  }
}
template <typename T>
void Scatter(const T* src, int64_t rows, int64_t B, int64_t b0, int64_t n, T* dst) {
  if (n == kLanes) {
    for (int64_t r = 0; r < rows; ++r) std::memcpy(dst + r * B + b0, src + r * kLanes, kLanes * sizeof(T));
    return;
  }
  for (int64_t r = 0; r < rows; ++r) std::memcpy(dst + r * B + b0, src + r * kLanes, n * sizeof(T));
}

// Scratch (zero-filled on request), aligned to the cache line so that no vector load or
// store of a lane block straddles two lines (std::vector's 16-byte alignment splits half
// of the 32-byte ones).
template <typename T>
struct Scratch {
  Scratch(int64_t n, bool zero) : n_(n), p_(static_cast<T*>(std::aligned_alloc(64, Bytes(n)))) {
    if (!p_) throw std::bad_alloc();
    if (zero) std::memset(p_, 0, Bytes(n));
  }
  ~Scratch() { std::free(p_); }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  static size_t Bytes(int64_t n) { return (n * sizeof(T) + 63) / 64 * 64; }
  T* data() { return p_; }
  T* begin() { return p_; }
  T* end() { return p_ + n_; }
  T& operator[](int64_t i) { return p_[i]; }
  int64_t n_;
  T* p_;
};

// run(j) for j in [0, blocks), spread over the caller and XLA's intra-op pool. Work is
// taken from a shared counter; a pool task that starts after every block was taken
// returns at once, so the caller never waits on a task that has not started.
inline void ForEachBlock(ffi::ThreadPool& pool, int64_t blocks, std::function<void(int64_t)> run) {
  struct Shared {
    std::function<void(int64_t)> run;
    int64_t blocks;
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
  };
  auto sh = std::make_shared<Shared>();
  sh->run = std::move(run);
  sh->blocks = blocks;
  auto drain = [](Shared& s) {
    for (;;) {
      const int64_t j = s.next.fetch_add(1);
      if (j >= s.blocks) return;
      s.run(j);
      s.done.fetch_add(1, std::memory_order_release);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), blocks) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([sh, drain] { drain(*sh); });
  drain(*sh);
  // the last blocks run on other threads: yield while waiting (on a busy machine a spinning
  // caller takes the time slices those threads need)
  while (sh->done.load(std::memory_order_acquire) < sh->blocks) std::this_thread::yield();
}

// The reverse passes' carried cotangent gV and their three accumulators (accR, accG, accP):
// each is an input the pass adds to and returns (XLA may give the output the input's
// buffer; otherwise the output starts as a copy of it).
struct Accumulators {
  float* gV;
  float* accR;
  float* accG;
  float* accP;
};

inline float* StartFrom(ffi::Buffer<ffi::F32> in, ffi::ResultBuffer<ffi::F32>& out) {
  float* dst = out->typed_data();
  const float* src = in.typed_data();
  if (dst != src) std::memcpy(dst, src, in.element_count() * sizeof(float));
  return dst;
}

inline Accumulators StartAccumulators(ffi::Buffer<ffi::F32> gv_in, ffi::Buffer<ffi::F32> accr_in,
                                      ffi::Buffer<ffi::F32> accg_in, ffi::Buffer<ffi::F32> accp_in,
                                      ffi::ResultBuffer<ffi::F32>& gv_out, ffi::ResultBuffer<ffi::F32>& accr_out,
                                      ffi::ResultBuffer<ffi::F32>& accg_out, ffi::ResultBuffer<ffi::F32>& accp_out) {
  return {StartFrom(gv_in, gv_out), StartFrom(accr_in, accr_out), StartFrom(accg_in, accg_out),
          StartFrom(accp_in, accp_out)};
}

// run(p, j) for every lane block j of a call with p.B lanes and p.L backups.
template <typename P>
ffi::Error RunLaneBlocks(ffi::ThreadPool& pool, const P& p, void (*run)(const P&, int64_t)) {
  if (p.L == 0) return ffi::Error::Success();
  ForEachBlock(pool, (p.B + kLanes - 1) / kLanes, [p, run](int64_t j) { run(p, j); });
  return ffi::Error::Success();
}

// The tail of a reverse pass's FFI binding: gV, accR, accG, accP in, the motion kernel's
// size and the terminal action as attributes, gV, accR, accG, accP out.
template <typename Binding>
auto BindAccumulators(Binding binding) {
  return std::move(binding).template Arg<ffi::Buffer<ffi::F32>>()  // gV
      .template Arg<ffi::Buffer<ffi::F32>>()            // accR
      .template Arg<ffi::Buffer<ffi::F32>>()            // accG
      .template Arg<ffi::Buffer<ffi::F32>>()            // accP
      .template Attr<int64_t>("kh")
      .template Attr<int64_t>("kw")
      .template Attr<int64_t>("terminal")
      .template Ret<ffi::Buffer<ffi::F32>>()
      .template Ret<ffi::Buffer<ffi::F32>>()
      .template Ret<ffi::Buffer<ffi::F32>>()
      .template Ret<ffi::Buffer<ffi::F32>>();
}

}  // namespace jaxplan_native

#endif  // JAXPLAN_NATIVE_COMMON_H_
