// What the C++ op files use from TensorFlow (included by each op's .cc).
#ifndef CHEAPER_NERF_TF_NATIVE_TF_OP_H_
#define CHEAPER_NERF_TF_NATIVE_TF_OP_H_

#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <string>
#include <utility>

#include "tensorflow/core/framework/op.h"
#include "tensorflow/core/framework/op_kernel.h"
#include "tensorflow/core/framework/shape_inference.h"
#include "tensorflow/core/platform/mutex.h"
#include "tensorflow/core/util/work_sharder.h"

using tensorflow::DEVICE_CPU;
using tensorflow::OpKernel;
using tensorflow::OpKernelConstruction;
using tensorflow::OpKernelContext;
using tensorflow::Tensor;
using tensorflow::TensorShape;
namespace shape_inference = tensorflow::shape_inference;

// The op's CPU threads (TensorFlow's intra-op pool).
inline int NumThreads(OpKernelContext* ctx) {
  return ctx->device()->tensorflow_cpu_worker_threads()->num_threads;
}

// work(begin, end) over [0, total) on the op's CPU threads, in shards TensorFlow sizes
// from cost_per_unit (about the cycles one unit takes): tensorflow::Shard on the
// intra-op pool.
template <typename Work>
inline void ParallelFor(OpKernelContext* ctx, int64_t total, int64_t cost_per_unit,
                        Work&& work) {
  auto* workers = ctx->device()->tensorflow_cpu_worker_threads();
  tensorflow::Shard(workers->num_threads, workers->workers, total, cost_per_unit,
                    std::forward<Work>(work));
}

// An op is a trust boundary: every input is checked before its memory is read.
// ExpectShape: OK when `t` has dims.size() dimensions and each dim equals the one given
// (-1: any size); otherwise InvalidArgument naming the input and what was expected.
inline absl::Status ExpectShape(const Tensor& t, const char* name,
                                std::initializer_list<int64_t> dims) {
  bool ok = t.dims() == static_cast<int>(dims.size());
  std::string want = "[";
  int a = 0;
  for (int64_t d : dims) {
    want += (a ? ", " : "") + (d < 0 ? std::string("*") : std::to_string(d));
    if (ok && d >= 0 && t.dim_size(a) != d) ok = false;
    ++a;
  }
  want += "]";
  if (ok) return absl::OkStatus();
  return tensorflow::errors::InvalidArgument(name, " must have shape ", want, ", got ",
                                             t.shape().DebugString());
}

// A float is usable as a coordinate: finite (NaN and inf give no sample, never an index).
inline bool Finite(float x) { return std::isfinite(x); }

#endif  // CHEAPER_NERF_TF_NATIVE_TF_OP_H_
