// Compositing of packed samples on the CPU: rendering/compositing.py's render_packed
// (its per-ray sums; the background and disparity stay in TF) as one forward and one
// backward op.
//
//   CompositePacked(rgb [K, 3], sigma [K], t [K], deltas [K], ray_ids [K] int32,
//                   num_rays [] int32)
//     -> color [R, 3] (sum w c), depth [R] (sum w t), acc [R] (sum w), weights [K]
//   CompositePackedGrad(the same inputs, d_color [R, 3], d_depth [R], d_acc [R],
//                       d_weights [K])
//     -> d_rgb [K, 3], d_sigma [K], d_t [K], d_deltas [K]
//
// Each ray's samples are contiguous and in order (ray_ids sorted, in [0, R)), as the
// TF path assumes; the op refuses any other order instead of compositing it wrongly, and
// a num_rays past kMaxRays before anything is sized by it.
// Per sample, as compositing.py: tau = min(min(delta > 0 ? sigma : 0, SIGMA_MAX) delta,
// TAU_MAX) in float32, alpha = -expm1(-tau) and T = exp(-sum_{j<i} tau_j) in float64
// (each ray's running sum, where the TF path differences two global sums), then cast;
// w = T alpha. The sums run in sample order in float32, as unsorted_segment_sum does.
// The gradient, with G_i = d_acc + d_color . c_i + d_depth t_i + d_weights_i:
//   dL/dtau_k = G_k T_k exp(-tau_k) - sum_{i>k} G_i w_i     (a reverse running sum)
// and through the caps as tf.minimum passes it (where the capped value is the smaller
// or equal one). A NaN density makes its ray's weights NaN from there on (the TF path's
// global cumsum carries it into every later ray as well; the op keeps it in its own).
// One pass per ray, parallel over rays, where the TF path runs about twenty ops, each a
// pass over [K].

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "tf_op.h"

namespace {

constexpr float kTauMax = 1e4f;      // compositing.TAU_MAX
constexpr float kSigmaMax = 1e30f;   // compositing.SIGMA_MAX
// The most rays a call composites: its outputs are [num_rays, 3] and [num_rays] whatever
// the samples, so num_rays is a count refused before anything is sized by it (an 8K
// frame has 2^25 pixels)
constexpr int32_t kMaxRays = int32_t{1} << 27;

// The packed samples both ops read (inputs 0-5), checked.
struct Packed {
  int64_t k = 0, rays = 0;
  std::vector<int64_t> starts;  // [rays + 1]: each ray's first sample
  const float *rgb = nullptr, *sigma = nullptr, *t = nullptr, *deltas = nullptr;
};

// InvalidArgument unless the six inputs agree: shapes, num_rays >= 0, ray ids sorted in
// [0, num_rays). Fills starts [R + 1] with each ray's first sample.
absl::Status CheckPacked(OpKernelContext* ctx, std::vector<int64_t>* starts) {
  using tensorflow::errors::InvalidArgument;
  const Tensor& rgb = ctx->input(0);
  TF_RETURN_IF_ERROR(ExpectShape(rgb, "rgb", {-1, 3}));
  const int64_t k = rgb.dim_size(0);
  if (k > INT32_MAX) return InvalidArgument("at most 2^31 - 1 samples, got ", k);
  const char* per_sample[] = {"sigma", "t", "deltas", "ray_ids"};
  for (int i = 1; i < 5; ++i) {
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(i), per_sample[i - 1], {k}));
  }
  TF_RETURN_IF_ERROR(ExpectShape(ctx->input(5), "num_rays", {}));
  const int32_t rays = ctx->input(5).scalar<int32_t>()();
  if (rays < 0 || rays > kMaxRays) {
    return InvalidArgument("num_rays = ", rays, " must lie in [0, ", kMaxRays, "]");
  }
  const int32_t* ids = ctx->input(4).flat<int32_t>().data();
  for (int64_t i = 0; i < k; ++i) {
    if (ids[i] < 0 || ids[i] >= rays) {
      return InvalidArgument("ray_ids[", i, "] = ", ids[i], " is outside [0, num_rays = ",
                             rays, ")");
    }
    if (i > 0 && ids[i] < ids[i - 1]) {
      return InvalidArgument("ray_ids must be sorted (each ray's samples contiguous): ",
                             "ray_ids[", i, "] = ", ids[i], " follows ", ids[i - 1]);
    }
  }
  starts->assign(static_cast<size_t>(rays) + 1, k);
  int64_t pos = 0;
  for (int64_t r = 0; r <= rays; ++r) {
    while (pos < k && ids[pos] < r) ++pos;
    (*starts)[r] = pos;
  }
  return absl::OkStatus();
}

// Packed's fields from the inputs, once CheckPacked accepts them.
absl::Status ReadPacked(OpKernelContext* ctx, Packed* p) {
  TF_RETURN_IF_ERROR(CheckPacked(ctx, &p->starts));
  p->k = ctx->input(0).dim_size(0);
  p->rays = static_cast<int64_t>(p->starts.size()) - 1;
  p->rgb = ctx->input(0).flat<float>().data();
  p->sigma = ctx->input(1).flat<float>().data();
  p->t = ctx->input(2).flat<float>().data();
  p->deltas = ctx->input(3).flat<float>().data();
  return absl::OkStatus();
}

// A float32 output of the given shape; its data.
absl::Status Output(OpKernelContext* ctx, int index, TensorShape shape, float** data) {
  Tensor* out = nullptr;
  TF_RETURN_IF_ERROR(ctx->allocate_output(index, shape, &out));
  *data = out->flat<float>().data();
  return absl::OkStatus();
}

// The capped optical depth of one sample, and where the caps pass the gradient, as
// tf.minimum (to its first argument where it is <= the second: never for a NaN) and
// tf.where do: pass_tau from tau to the product, pass_cap from the capped density to
// the density.
struct Depth {
  float tau;
  float capped_sigma;
  bool pass_tau;
  bool pass_cap;
};

inline Depth OpticalDepth(float sigma, float delta) {
  const float s0 = delta > 0.0f ? sigma : 0.0f;
  const float s = std::min(s0, kSigmaMax);  // NaN stays NaN
  const float prod = s * delta;
  Depth d;
  d.tau = prod > kTauMax ? kTauMax : prod;  // NaN stays NaN, as tf.minimum keeps it
  d.capped_sigma = s;
  d.pass_tau = prod <= kTauMax;
  d.pass_cap = delta > 0.0f && s0 <= kSigmaMax;
  return d;
}

class CompositePackedOp : public OpKernel {
 public:
  explicit CompositePackedOp(OpKernelConstruction* ctx) : OpKernel(ctx) {}

  void Compute(OpKernelContext* ctx) override {
    Packed p;
    OP_REQUIRES_OK(ctx, ReadPacked(ctx, &p));
    const int64_t rays = p.rays;
    const std::vector<int64_t>& starts = p.starts;
    const float *rgb = p.rgb, *sigma = p.sigma, *t = p.t, *deltas = p.deltas;
    float *color, *depth, *acc, *w;
    OP_REQUIRES_OK(ctx, Output(ctx, 0, TensorShape({rays, 3}), &color));
    OP_REQUIRES_OK(ctx, Output(ctx, 1, TensorShape({rays}), &depth));
    OP_REQUIRES_OK(ctx, Output(ctx, 2, TensorShape({rays}), &acc));
    OP_REQUIRES_OK(ctx, Output(ctx, 3, TensorShape({p.k}), &w));
    ParallelFor(ctx, rays, 200,
                      [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        double excl = 0.0;
        float a = 0.0f, c0 = 0.0f, c1 = 0.0f, c2 = 0.0f, d = 0.0f;
        for (int64_t i = starts[r]; i < starts[r + 1]; ++i) {
          const double tau = OpticalDepth(sigma[i], deltas[i]).tau;
          const float trans = static_cast<float>(std::exp(-std::max(excl, 0.0)));
          const float wi = trans * static_cast<float>(-std::expm1(-tau));
          excl += tau;
          w[i] = wi;
          a += wi;
          c0 += wi * rgb[3 * i];
          c1 += wi * rgb[3 * i + 1];
          c2 += wi * rgb[3 * i + 2];
          d += wi * t[i];
        }
        acc[r] = a;
        color[3 * r] = c0;
        color[3 * r + 1] = c1;
        color[3 * r + 2] = c2;
        depth[r] = d;
      }
    });
  }
};

class CompositePackedGradOp : public OpKernel {
 public:
  explicit CompositePackedGradOp(OpKernelConstruction* ctx) : OpKernel(ctx) {}

  void Compute(OpKernelContext* ctx) override {
    Packed p;
    OP_REQUIRES_OK(ctx, ReadPacked(ctx, &p));
    const int64_t k = p.k, rays = p.rays;
    const std::vector<int64_t>& starts = p.starts;
    const float *rgb = p.rgb, *sigma = p.sigma, *t = p.t, *deltas = p.deltas;
    OP_REQUIRES_OK(ctx, ExpectShape(ctx->input(6), "d_color", {rays, 3}));
    OP_REQUIRES_OK(ctx, ExpectShape(ctx->input(7), "d_depth", {rays}));
    OP_REQUIRES_OK(ctx, ExpectShape(ctx->input(8), "d_acc", {rays}));
    OP_REQUIRES_OK(ctx, ExpectShape(ctx->input(9), "d_weights", {k}));
    float *d_rgb, *d_sigma, *d_t, *d_delta;
    OP_REQUIRES_OK(ctx, Output(ctx, 0, TensorShape({k, 3}), &d_rgb));
    OP_REQUIRES_OK(ctx, Output(ctx, 1, TensorShape({k}), &d_sigma));
    OP_REQUIRES_OK(ctx, Output(ctx, 2, TensorShape({k}), &d_t));
    OP_REQUIRES_OK(ctx, Output(ctx, 3, TensorShape({k}), &d_delta));
    const float* g_color = ctx->input(6).flat<float>().data();
    const float* g_depth = ctx->input(7).flat<float>().data();
    const float* g_acc = ctx->input(8).flat<float>().data();
    const float* g_w = ctx->input(9).flat<float>().data();
    ParallelFor(ctx, rays, 400,
                      [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t s = starts[r], e = starts[r + 1];
        // forward: w_i into d_t, T_i exp(-tau_i) into d_sigma (both read back below)
        double excl = 0.0;
        for (int64_t i = s; i < e; ++i) {
          const double tau = OpticalDepth(sigma[i], deltas[i]).tau;
          const double trans = static_cast<float>(std::exp(-std::max(excl, 0.0)));
          d_t[i] = static_cast<float>(trans) * static_cast<float>(-std::expm1(-tau));
          d_sigma[i] = static_cast<float>(trans * std::exp(-tau));
          excl += tau;
        }
        // backward, from the ray's last sample: later = sum_{i>k} G_i w_i
        const float gc0 = g_color[3 * r], gc1 = g_color[3 * r + 1], gc2 = g_color[3 * r + 2];
        double later = 0.0;
        for (int64_t i = e - 1; i >= s; --i) {
          const float wi = d_t[i];
          const double g = static_cast<double>(g_acc[r]) + gc0 * rgb[3 * i] +
                           gc1 * rgb[3 * i + 1] + gc2 * rgb[3 * i + 2] +
                           static_cast<double>(g_depth[r]) * t[i] + g_w[i];
          const double d_tau = g * d_sigma[i] - later;
          later += g * wi;
          const Depth dep = OpticalDepth(sigma[i], deltas[i]);
          // the product's gradient times each factor, as TF's chain rule takes it (so a
          // NaN density gives a NaN delta gradient there, as in the TF path)
          const float d_prod = dep.pass_tau ? static_cast<float>(d_tau) : 0.0f;
          d_sigma[i] = dep.pass_cap ? d_prod * deltas[i] : 0.0f;
          d_delta[i] = d_prod * dep.capped_sigma;
          d_rgb[3 * i] = wi * gc0;
          d_rgb[3 * i + 1] = wi * gc1;
          d_rgb[3 * i + 2] = wi * gc2;
          d_t[i] = wi * g_depth[r];
        }
      }
    });
  }
};

}  // namespace

REGISTER_OP("CompositePacked")
    .Input("rgb: float")
    .Input("sigma: float")
    .Input("t: float")
    .Input("deltas: float")
    .Input("ray_ids: int32")
    .Input("num_rays: int32")
    .Output("color: float")
    .Output("depth: float")
    .Output("acc: float")
    .Output("weights: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      shape_inference::ShapeHandle rgb;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &rgb));
      for (int i = 1; i < 5; ++i) {
        shape_inference::ShapeHandle v;
        TF_RETURN_IF_ERROR(c->WithRank(c->input(i), 1, &v));
      }
      shape_inference::ShapeHandle n;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(5), 0, &n));
      auto r = c->UnknownDim();
      c->set_output(0, c->Matrix(r, 3));
      c->set_output(1, c->Vector(r));
      c->set_output(2, c->Vector(r));
      c->set_output(3, c->Vector(c->Dim(rgb, 0)));
      return absl::OkStatus();
    });

REGISTER_OP("CompositePackedGrad")
    .Input("rgb: float")
    .Input("sigma: float")
    .Input("t: float")
    .Input("deltas: float")
    .Input("ray_ids: int32")
    .Input("num_rays: int32")
    .Input("d_color: float")
    .Input("d_depth: float")
    .Input("d_acc: float")
    .Input("d_weights: float")
    .Output("d_rgb: float")
    .Output("d_sigma: float")
    .Output("d_t: float")
    .Output("d_deltas: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      shape_inference::ShapeHandle rgb;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &rgb));
      c->set_output(0, c->Matrix(c->Dim(rgb, 0), 3));
      for (int i = 1; i < 4; ++i) c->set_output(i, c->Vector(c->Dim(rgb, 0)));
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("CompositePacked").Device(DEVICE_CPU), CompositePackedOp);
REGISTER_KERNEL_BUILDER(Name("CompositePackedGrad").Device(DEVICE_CPU),
                        CompositePackedGradOp);
