// The hash field's step between its two MLPs (fields/hash_field.py) as one op each way.
//
//   FieldHead(out [N, 1 + G], viewdirs [N, 3]) -> raw [N], color_in [N, G + 16]
//     raw = out[:, 0] (the density logit); color_in = [out[:, 1:], SH(viewdirs)], the 16
//     real spherical harmonics of degree <= 3 of fields/hash_encoding.py's
//     spherical_harmonics, computed with its float32 operations in its order (the
//     library is built with -ffp-contract=off), so both give the same bits.
//   FieldHeadGrad(out [N, 1 + G], d_raw [N], d_color_in [N, G + 16]) -> d_out [N, 1 + G]
//     = [d_raw, d_color_in[:, :G]]; the view directions get no gradient (they are data).
//     out is the forward's input, read for its shape only: the upstream gradients must
//     have the forward outputs' shapes, or d_out would not fit out.
//
// In TensorFlow ops the same step is a split, 16 products stacked and transposed, a
// concat and their gradients: four times this op's time in a lego_100 cheaper_hash step
// (docs/roofline.md), for 31 floats a point.

#include <algorithm>
#include <cstdint>

#include "tf_op.h"

namespace {

constexpr int kSH = 16;

// fields/hash_encoding.py's _SH_C, each as the float32 its Python float becomes
constexpr float kC0 = 0.28209479177387814f, kC1 = 0.4886025119029199f,
                kC2 = 1.0925484305920792f, kC3 = 0.31539156525252005f,
                kC4 = 0.5462742152960396f, kC5 = 0.5900435899266435f,
                kC6 = 2.890611442640554f, kC7 = 0.4570457994644658f,
                kC8 = 0.3731763325901154f, kC9 = 1.445305721320277f;

// spherical_harmonics' 16 terms at (x, y, z), written as its Python expressions
// evaluate (left to right; -c a constant of its own)
inline void Harmonics(float x, float y, float z, float* sh) {
  const float xx = x * x, yy = y * y, zz = z * z;
  sh[0] = kC0;
  sh[1] = -kC1 * y;
  sh[2] = kC1 * z;
  sh[3] = -kC1 * x;
  sh[4] = kC2 * x * y;
  sh[5] = -kC2 * y * z;
  sh[6] = kC3 * (3.0f * zz - 1.0f);
  sh[7] = -kC2 * x * z;
  sh[8] = kC4 * (xx - yy);
  sh[9] = kC5 * y * (yy - 3.0f * xx);
  sh[10] = kC6 * x * y * z;
  sh[11] = kC7 * y * (1.0f - 5.0f * zz);
  sh[12] = kC8 * z * (5.0f * zz - 3.0f);
  sh[13] = kC7 * x * (1.0f - 5.0f * zz);
  sh[14] = kC9 * z * (xx - yy);
  sh[15] = kC5 * x * (3.0f * yy - xx);
}

// InvalidArgument unless out is [N, 1 + G] (G >= 0) and viewdirs [N, 3]
absl::Status CheckHead(const Tensor& out, const Tensor& viewdirs) {
  TF_RETURN_IF_ERROR(ExpectShape(out, "out (the density network's output)", {-1, -1}));
  if (out.dim_size(1) < 1)
    return tensorflow::errors::InvalidArgument(
        "out (the density network's output) needs a column for the density, got ",
        out.shape().DebugString());
  return ExpectShape(viewdirs, "viewdirs", {out.dim_size(0), 3});
}

class FieldHeadOp : public OpKernel {
 public:
  explicit FieldHeadOp(OpKernelConstruction* ctx) : OpKernel(ctx) {}

  void Compute(OpKernelContext* ctx) override {
    const Tensor& out = ctx->input(0);
    const Tensor& viewdirs = ctx->input(1);
    OP_REQUIRES_OK(ctx, CheckHead(out, viewdirs));
    const int64_t n = out.dim_size(0), width = out.dim_size(1), geo = width - 1;
    Tensor *raw = nullptr, *color = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({n}), &raw));
    OP_REQUIRES_OK(ctx, ctx->allocate_output(1, TensorShape({n, geo + kSH}), &color));
    const float* o = out.flat<float>().data();
    const float* d = viewdirs.flat<float>().data();
    float* r = raw->flat<float>().data();
    float* c = color->flat<float>().data();
    ParallelFor(ctx, n, 40 * (geo + kSH),
                      [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const float* row = o + i * width;
        float* dst = c + i * (geo + kSH);
        r[i] = row[0];
        std::copy(row + 1, row + width, dst);
        Harmonics(d[3 * i], d[3 * i + 1], d[3 * i + 2], dst + geo);
      }
    });
  }
};

class FieldHeadGradOp : public OpKernel {
 public:
  explicit FieldHeadGradOp(OpKernelConstruction* ctx) : OpKernel(ctx) {}

  void Compute(OpKernelContext* ctx) override {
    const Tensor& out = ctx->input(0);
    const Tensor& d_raw = ctx->input(1);
    const Tensor& d_color = ctx->input(2);
    OP_REQUIRES_OK(ctx, ExpectShape(out, "out", {-1, -1}));
    OP_REQUIRES(ctx, out.dim_size(1) >= 1,
                tensorflow::errors::InvalidArgument(
                    "out needs the density's column, got ", out.shape().DebugString()));
    const int64_t n = out.dim_size(0), geo = out.dim_size(1) - 1, cols = geo + kSH;
    OP_REQUIRES_OK(ctx, ExpectShape(d_raw, "d_raw", {n}));
    OP_REQUIRES_OK(ctx, ExpectShape(d_color, "d_color_in", {n, cols}));
    Tensor* d_out = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({n, geo + 1}), &d_out));
    const float* dr = d_raw.flat<float>().data();
    const float* dc = d_color.flat<float>().data();
    float* g = d_out->flat<float>().data();
    ParallelFor(ctx, n, 8 * (geo + 1),
                      [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        g[i * (geo + 1)] = dr[i];
        std::copy(dc + i * cols, dc + i * cols + geo, g + i * (geo + 1) + 1);
      }
    });
  }
};

}  // namespace

REGISTER_OP("FieldHead")
    .Input("out: float")
    .Input("viewdirs: float")
    .Output("raw: float")
    .Output("color_in: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      shape_inference::ShapeHandle out, dirs;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &out));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(1), 2, &dirs));
      shape_inference::DimensionHandle geo, width;
      TF_RETURN_IF_ERROR(c->Subtract(c->Dim(out, 1), 1, &geo));
      TF_RETURN_IF_ERROR(c->Add(geo, kSH, &width));
      c->set_output(0, c->Vector(c->Dim(out, 0)));
      c->set_output(1, c->Matrix(c->Dim(out, 0), width));
      return absl::OkStatus();
    });

REGISTER_OP("FieldHeadGrad")
    .Input("out: float")
    .Input("d_raw: float")
    .Input("d_color_in: float")
    .Output("d_out: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      shape_inference::ShapeHandle out, d_raw, d_color;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &out));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(1), 1, &d_raw));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(2), 2, &d_color));
      c->set_output(0, out);
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("FieldHead").Device(DEVICE_CPU), FieldHeadOp);
REGISTER_KERNEL_BUILDER(Name("FieldHeadGrad").Device(DEVICE_CPU), FieldHeadGradOp);
