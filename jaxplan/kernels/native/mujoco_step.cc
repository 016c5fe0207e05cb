// C MuJoCo's reset and step of a batch of environments as XLA FFI targets: the C backend
// of the MuJoCo tasks (envs/mjx/c_physics.py) without a Python callback per step.
//
// Per environment, the calls of Gymnasium's MujocoEnv (and of c_physics.py's callback
// form, the same calls through the Python bindings):
//
//   step:  mj_setState(m, d, state, mjSTATE_INTEGRATION); d->ctrl = action;
//          mj_step(m, d) frame_skip times; [mj_rnePostConstraint(m, d)];
//          state' = mj_getState(m, d, mjSTATE_INTEGRATION)
//   init:  mj_resetData(m, d); d->qpos = qpos; d->qvel = qvel; mj_forward(m, d)
//
// then the fields the tasks read, as float32, and the float64 integration state as the bits
// of its values (uint32 pairs, the layout numpy's .view(np.uint32) gives). The state
// travels in the JAX program, so the step reads nothing but its inputs: the scratch mjData
// it runs in is overwritten by mj_setState (init: mj_resetData) before anything is read.
//
// Attributes: ``model`` (the address of a live mjModel that the Python side keeps alive
// as long as the compiled program may run), ``frame_skip``, ``post_constraint`` (0 / 1),
// ``fields``: the ids of the fields returned after the state, in order (kFields below;
// c_physics.FIELDS has the same order). Inputs and outputs have any leading batch
// dimensions (vmap_method="broadcast_all"); environments are spread over XLA's intra-op
// pool in blocks of kEnvsPerTask, each block in a scratch mjData taken from a pool per
// model.

#include <cstdint>
#include <cstring>
#include <mutex>
#include <unordered_map>
#include <vector>

#include <mujoco/mujoco.h>

#include "common.h"

namespace {

using jaxplan_native::ForEachBlock;

constexpr int kStateSpec = mjSTATE_INTEGRATION;
// Below this many environments per task, handing work to another thread costs more than
// it saves (the same threshold as c_physics.CPhysics.ENVS_PER_THREAD).
constexpr int64_t kEnvsPerTask = 4;

// The CData fields in c_physics.FIELDS' order: where each sits in mjData and its size.
enum Field { kQpos, kQvel, kCtrl, kXpos, kXipos, kCvel, kCinert, kCfrcExt, kQfrcActuator, kTenLength, kTenVelocity,
             kFields };

int64_t FieldSize(const mjModel* m, int64_t f) {
  switch (f) {
    case kQpos: return m->nq;
    case kQvel: case kQfrcActuator: return m->nv;
    case kCtrl: return m->nu;
    case kXpos: case kXipos: return 3 * m->nbody;
    case kCvel: case kCfrcExt: return 6 * m->nbody;
    case kCinert: return 10 * m->nbody;
    case kTenLength: case kTenVelocity: return m->ntendon;
    default: return -1;
  }
}

const mjtNum* FieldData(const mjData* d, int64_t f) {
  switch (f) {
    case kQpos: return d->qpos;
    case kQvel: return d->qvel;
    case kCtrl: return d->ctrl;
    case kXpos: return d->xpos;
    case kXipos: return d->xipos;
    case kCvel: return d->cvel;
    case kCinert: return d->cinert;
    case kCfrcExt: return d->cfrc_ext;
    case kQfrcActuator: return d->qfrc_actuator;
    case kTenLength: return d->ten_length;
    case kTenVelocity: return d->ten_velocity;
    default: return nullptr;
  }
}

// Scratch mjData per model, reused across calls: taken for one block, given back after.
class DataPool {
 public:
  mjData* Take(const mjModel* m) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      auto& free = free_[m];
      if (!free.empty()) {
        mjData* d = free.back();
        free.pop_back();
        return d;
      }
    }
    return mj_makeData(m);
  }
  void Give(const mjModel* m, mjData* d) {
    std::lock_guard<std::mutex> lock(mu_);
    free_[m].push_back(d);
  }

 private:
  std::mutex mu_;
  std::unordered_map<const mjModel*, std::vector<mjData*>> free_;
};

DataPool& Pool() {
  static DataPool* pool = new DataPool();  // never destroyed: XLA may call during exit
  return *pool;
}

struct Outputs {
  double* state;  // (B, nstate) float64, written as the bits of the uint32 output
  std::vector<float*> fields;
  std::vector<int64_t> ids, sizes;
};

void Read(const mjModel* m, const mjData* d, int64_t nstate, const Outputs& out, int64_t i) {
  mj_getState(m, d, out.state + i * nstate, kStateSpec);
  for (size_t k = 0; k < out.ids.size(); ++k) {
    const mjtNum* src = FieldData(d, out.ids[k]);
    float* dst = out.fields[k] + i * out.sizes[k];
    for (int64_t j = 0; j < out.sizes[k]; ++j) dst[j] = static_cast<float>(src[j]);
  }
}

// The outputs after the state: one float32 buffer per field id, (B, size) elements each.
ffi::Error BindOutputs(const mjModel* m, int64_t B, ffi::Span<const int64_t> ids, ffi::RemainingRets& rets,
                       Outputs& out) {
  if (rets.size() != ids.size()) return ffi::Error::InvalidArgument("mujoco_step: one output per field id");
  for (size_t k = 0; k < ids.size(); ++k) {
    const int64_t size = FieldSize(m, ids[k]);
    auto r = rets.get<ffi::Buffer<ffi::F32>>(k);
    if (size < 0 || !r.has_value()) return ffi::Error::InvalidArgument("mujoco_step: a field id or output is wrong");
    if (static_cast<int64_t>((*r)->element_count()) != B * size)
      return ffi::Error::InvalidArgument("mujoco_step: a field's output has the wrong size");
    out.fields.push_back((*r)->typed_data());
    out.ids.push_back(ids[k]);
    out.sizes.push_back(size);
  }
  return ffi::Error::Success();
}

// run(d, i) for every environment i < B, in blocks over the pool, each block in one
// scratch mjData.
template <typename Run>
void ForEachEnvironment(ffi::ThreadPool& pool, const mjModel* m, int64_t B, const Run& run) {
  auto block = [m, B, &run](int64_t j) {
    mjData* d = Pool().Take(m);
    for (int64_t i = j * kEnvsPerTask; i < std::min(B, (j + 1) * kEnvsPerTask); ++i) run(d, i);
    Pool().Give(m, d);
  };
  const int64_t blocks = (B + kEnvsPerTask - 1) / kEnvsPerTask;
  if (blocks <= 1) {
    if (B > 0) block(0);
    return;
  }
  ForEachBlock(pool, blocks, block);
}

ffi::Error Step(ffi::ThreadPool pool, ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::F32> action, int64_t model,
                int64_t frame_skip, int64_t post_constraint, ffi::Span<const int64_t> fields,
                ffi::ResultBuffer<ffi::U32> new_state, ffi::RemainingRets rets) {
  const mjModel* m = reinterpret_cast<const mjModel*>(model);
  if (m == nullptr || frame_skip < 1) return ffi::Error::InvalidArgument("mujoco_step: no model, or frame_skip < 1");
  const int64_t nstate = mj_stateSize(m, kStateSpec);
  const int64_t B = m->nu > 0 ? static_cast<int64_t>(action.element_count()) / m->nu : 0;
  if (m->nu == 0 || static_cast<int64_t>(action.element_count()) != B * m->nu ||
      static_cast<int64_t>(state.element_count()) != 2 * B * nstate ||
      static_cast<int64_t>(new_state->element_count()) != 2 * B * nstate)
    return ffi::Error::InvalidArgument("mujoco_step: state (..., 2 * nstate) uint32 and action (..., nu)");
  Outputs out;
  out.state = reinterpret_cast<double*>(new_state->typed_data());
  if (auto e = BindOutputs(m, B, fields, rets, out); !e.success()) return e;
  const double* states = reinterpret_cast<const double*>(state.typed_data());
  const float* actions = action.typed_data();
  ForEachEnvironment(pool, m, B, [&](mjData* d, int64_t i) {
    mj_setState(m, d, states + i * nstate, kStateSpec);
    for (int k = 0; k < m->nu; ++k) d->ctrl[k] = static_cast<mjtNum>(actions[i * m->nu + k]);
    for (int64_t s = 0; s < frame_skip; ++s) mj_step(m, d);
    if (post_constraint) mj_rnePostConstraint(m, d);
    Read(m, d, nstate, out, i);
  });
  return ffi::Error::Success();
}

ffi::Error Init(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> qpos, ffi::Buffer<ffi::F32> qvel, int64_t model,
                ffi::Span<const int64_t> fields, ffi::ResultBuffer<ffi::U32> new_state, ffi::RemainingRets rets) {
  const mjModel* m = reinterpret_cast<const mjModel*>(model);
  if (m == nullptr || m->nq == 0) return ffi::Error::InvalidArgument("mujoco_init: no model, or a model without qpos");
  const int64_t nstate = mj_stateSize(m, kStateSpec);
  const int64_t B = static_cast<int64_t>(qpos.element_count()) / m->nq;
  if (static_cast<int64_t>(qpos.element_count()) != B * m->nq ||
      static_cast<int64_t>(qvel.element_count()) != B * m->nv ||
      static_cast<int64_t>(new_state->element_count()) != 2 * B * nstate)
    return ffi::Error::InvalidArgument("mujoco_init: qpos (..., nq) and qvel (..., nv) float32");
  Outputs out;
  out.state = reinterpret_cast<double*>(new_state->typed_data());
  if (auto e = BindOutputs(m, B, fields, rets, out); !e.success()) return e;
  const float* qp = qpos.typed_data();
  const float* qv = qvel.typed_data();
  ForEachEnvironment(pool, m, B, [&](mjData* d, int64_t i) {
    mj_resetData(m, d);
    for (int k = 0; k < m->nq; ++k) d->qpos[k] = static_cast<mjtNum>(qp[i * m->nq + k]);
    for (int k = 0; k < m->nv; ++k) d->qvel[k] = static_cast<mjtNum>(qv[i * m->nv + k]);
    mj_forward(m, d);
    Read(m, d, nstate, out, i);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanMujocoStep, Step,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::U32>>()  // state bits
                                  .Arg<ffi::Buffer<ffi::F32>>()  // action
                                  .Attr<int64_t>("model")
                                  .Attr<int64_t>("frame_skip")
                                  .Attr<int64_t>("post_constraint")
                                  .Attr<ffi::Span<const int64_t>>("fields")
                                  .Ret<ffi::Buffer<ffi::U32>>()  // state bits
                                  .RemainingRets());              // fields

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxplanMujocoInit, Init,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // qpos
                                  .Arg<ffi::Buffer<ffi::F32>>()  // qvel
                                  .Attr<int64_t>("model")
                                  .Attr<ffi::Span<const int64_t>>("fields")
                                  .Ret<ffi::Buffer<ffi::U32>>()  // state bits
                                  .RemainingRets());              // fields
