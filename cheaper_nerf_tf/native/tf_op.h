// What both C++ op files use from TensorFlow (included by hash_encoding.cc, marching.cc).
#ifndef CHEAPER_NERF_TF_NATIVE_TF_OP_H_
#define CHEAPER_NERF_TF_NATIVE_TF_OP_H_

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

#endif  // CHEAPER_NERF_TF_NATIVE_TF_OP_H_
