// The multiresolution hash encoding (Instant-NGP) on the CPU: forward and backward, as
// TensorFlow ops. fields/native.py builds this file
// with tf.sysconfig's flags and loads it; fields/hash_encoding.py holds the pure-TF path
// these ops are tested against (tests/test_native.py) and fall back to.
//
//   HashEncode(points [N, 3] in [0, 1]^3, table [rows, F]) -> features [N, L F]
//   HashEncodeGrad(points [N, 3], d_features [N, L F]) -> d_table [rows, F]
//
// Level l has resolution N_l, its rows start at offsets[l] and number sizes[l]; a level
// is hashed when its (N_l + 1)^3 corners do not fit in sizes[l] (then sizes[l] is a power
// of 2), as in level_sizes(). Corner weights and indices follow HashEncoding.call
// exactly (same float32 operations), so the two differ only in the order of the
// 8-corner sum.
//
// Why level-major loops: one level's table (2^15 x 2 floats = 256 KiB) stays in the L2
// cache while a block of points is looked up in it. The backward pass is parallel over
// levels, whose rows are disjoint, so its scatter-add needs no atomics.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "tf_op.h"

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;
// points per block of the forward pass: a block's points and features stay in L1/L2
constexpr int64_t kBlock = 1024;

struct Level {
  float res;        // N_l
  int64_t offset;   // first row
  int64_t size;     // rows
  int64_t stride;   // N_l + 1 (dense levels)
  bool hashed;
};

// The levels from the op's attributes (checked by the Python caller, native.py).
void ReadLevels(OpKernelConstruction* ctx, std::vector<Level>* levels) {
  std::vector<int64_t> res, offsets, sizes;
  OP_REQUIRES_OK(ctx, ctx->GetAttr("resolutions", &res));
  OP_REQUIRES_OK(ctx, ctx->GetAttr("offsets", &offsets));
  OP_REQUIRES_OK(ctx, ctx->GetAttr("sizes", &sizes));
  OP_REQUIRES(ctx, !res.empty() && res.size() == offsets.size() && res.size() == sizes.size(),
              tensorflow::errors::InvalidArgument(
                  "resolutions, offsets and sizes need one entry per level"));
  for (size_t l = 0; l < res.size(); ++l) {
    const int64_t n = res[l] + 1;
    levels->push_back({static_cast<float>(res[l]), offsets[l], sizes[l], n, n * n * n > sizes[l]});
  }
}

// The 8 corners of point p's cell at one level: table rows and trilinear weights.
inline void Corners(const float* p, const Level& lv, int64_t rows[8], float w[8]) {
  float frac[3];
  uint32_t cell[3];
  for (int a = 0; a < 3; ++a) {
    const float x = std::min(std::max(p[a], 0.0f), 1.0f);
    const float pos = x * lv.res;
    const float c = std::min(std::floor(pos), lv.res - 1.0f);
    frac[a] = pos - c;
    cell[a] = static_cast<uint32_t>(c);
  }
  for (int c = 0; c < 8; ++c) {
    const uint32_t ox = (c >> 2) & 1, oy = (c >> 1) & 1, oz = c & 1;
    const uint32_t vx = cell[0] + ox, vy = cell[1] + oy, vz = cell[2] + oz;
    int64_t i;
    if (lv.hashed) {
      // the low bits of the int64 products of the TF path are those of uint32 products
      i = static_cast<int64_t>((vx ^ (vy * kPrime1) ^ (vz * kPrime2)) &
                               static_cast<uint32_t>(lv.size - 1));
    } else {
      i = vx + vy * lv.stride + vz * lv.stride * lv.stride;
    }
    rows[c] = lv.offset + i;
    const float wx = ox ? frac[0] : 1.0f - frac[0];
    const float wy = oy ? frac[1] : 1.0f - frac[1];
    const float wz = oz ? frac[2] : 1.0f - frac[2];
    w[c] = wx * wy * wz;
  }
}

class HashEncodeOp : public OpKernel {
 public:
  explicit HashEncodeOp(OpKernelConstruction* ctx) : OpKernel(ctx) { ReadLevels(ctx, &levels_); }

  // Points [b0, b1) in blocks of kBlock, level by level; kF = 0: F at run time (f).
  template <int kF>
  void EncodeBlocks(const float* p, const float* t, float* o, int64_t b0, int64_t b1,
                    int64_t width, int64_t f) const {
    constexpr int kMax = kF > 0 ? kF : 8;
    for (int64_t s = b0; s < b1; s += kBlock) {
      const int64_t e = std::min(s + kBlock, b1);
      for (size_t l = 0; l < levels_.size(); ++l) {
        const Level& lv = levels_[l];
        for (int64_t i = s; i < e; ++i) {
          int64_t rows[8];
          float w[8];
          Corners(p + 3 * i, lv, rows, w);
          float* dst = o + i * width + l * f;
          if (kF > 0) {
            float acc[kMax] = {};
            for (int c = 0; c < 8; ++c) {
              const float* src = t + rows[c] * kF;
              for (int k = 0; k < kF; ++k) acc[k] += w[c] * src[k];
            }
            for (int k = 0; k < kF; ++k) dst[k] = acc[k];
          } else {
            for (int64_t k = 0; k < f; ++k) dst[k] = 0.0f;
            for (int c = 0; c < 8; ++c) {
              const float* src = t + rows[c] * f;
              for (int64_t k = 0; k < f; ++k) dst[k] += w[c] * src[k];
            }
          }
        }
      }
    }
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& points = ctx->input(0);
    const Tensor& table = ctx->input(1);
    OP_REQUIRES(ctx, points.dims() == 2 && points.dim_size(1) == 3,
                tensorflow::errors::InvalidArgument("points must be [N, 3]"));
    OP_REQUIRES(ctx, table.dims() == 2,
                tensorflow::errors::InvalidArgument("table must be [rows, F]"));
    const int64_t n = points.dim_size(0), f = table.dim_size(1);
    const int64_t num_levels = static_cast<int64_t>(levels_.size());
    OP_REQUIRES(ctx, levels_.empty() ||
                levels_.back().offset + levels_.back().size <= table.dim_size(0),
                tensorflow::errors::InvalidArgument("the table has fewer rows than the levels"));
    Tensor* out = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({n, num_levels * f}), &out));
    const float* p = points.flat<float>().data();
    const float* t = table.flat<float>().data();
    float* o = out->flat<float>().data();
    const int64_t width = num_levels * f;
    auto work = [&](int64_t begin, int64_t end) {
      const int64_t b_end = std::min(end * kBlock, n);
      switch (f) {  // a compile-time F keeps the sums in registers
        case 1: EncodeBlocks<1>(p, t, o, begin * kBlock, b_end, width, 1); break;
        case 2: EncodeBlocks<2>(p, t, o, begin * kBlock, b_end, width, 2); break;
        case 4: EncodeBlocks<4>(p, t, o, begin * kBlock, b_end, width, 4); break;
        case 8: EncodeBlocks<8>(p, t, o, begin * kBlock, b_end, width, 8); break;
        default: EncodeBlocks<0>(p, t, o, begin * kBlock, b_end, width, f);
      }
    };
    const int64_t blocks = (n + kBlock - 1) / kBlock;
    tensorflow::Shard(NumThreads(ctx), ctx->device()->tensorflow_cpu_worker_threads()->workers,
                      blocks, kBlock * num_levels * 100, work);
  }

 private:
  std::vector<Level> levels_;
};

class HashEncodeGradOp : public OpKernel {
 public:
  explicit HashEncodeGradOp(OpKernelConstruction* ctx)
      : OpKernel(ctx) {
    ReadLevels(ctx, &levels_);
    OP_REQUIRES_OK(ctx, ctx->GetAttr("rows", &rows_));
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& points = ctx->input(0);
    const Tensor& grad = ctx->input(1);
    const int64_t num_levels = static_cast<int64_t>(levels_.size());
    OP_REQUIRES(ctx, points.dims() == 2 && points.dim_size(1) == 3,
                tensorflow::errors::InvalidArgument("points must be [N, 3]"));
    OP_REQUIRES(ctx, grad.dims() == 2 && grad.dim_size(0) == points.dim_size(0) &&
                num_levels > 0 && grad.dim_size(1) % num_levels == 0,
                tensorflow::errors::InvalidArgument("d_features must be [N, L F]"));
    const int64_t n = points.dim_size(0), f = grad.dim_size(1) / num_levels;
    Tensor* out = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({rows_, f}), &out));
    const float* p = points.flat<float>().data();
    const float* g = grad.flat<float>().data();
    float* d = out->flat<float>().data();
    const int64_t width = num_levels * f;
    // rows that belong to no level (none with level_sizes' layout) stay zero
    const int64_t used = levels_.back().offset + levels_.back().size;
    std::memset(d + used * f, 0, sizeof(float) * (rows_ - used) * f);
    auto work = [&](int64_t begin, int64_t end) {
      for (int64_t l = begin; l < end; ++l) {
        const Level& lv = levels_[l];
        std::memset(d + lv.offset * f, 0, sizeof(float) * lv.size * f);
        for (int64_t i = 0; i < n; ++i) {
          int64_t rows[8];
          float w[8];
          Corners(p + 3 * i, lv, rows, w);
          const float* src = g + i * width + l * f;
          for (int c = 0; c < 8; ++c) {
            float* dst = d + rows[c] * f;
            for (int64_t k = 0; k < f; ++k) dst[k] += w[c] * src[k];
          }
        }
      }
    };
    tensorflow::Shard(NumThreads(ctx), ctx->device()->tensorflow_cpu_worker_threads()->workers,
                      num_levels, std::max<int64_t>(n, 1) * 100, work);
  }

 private:
  std::vector<Level> levels_;
  int64_t rows_ = 0;
};

}  // namespace

REGISTER_OP("HashEncode")
    .Input("points: float")
    .Input("table: float")
    .Attr("resolutions: list(int)")
    .Attr("offsets: list(int)")
    .Attr("sizes: list(int)")
    .Output("features: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      std::vector<int64_t> res;
      TF_RETURN_IF_ERROR(c->GetAttr("resolutions", &res));
      shape_inference::DimensionHandle width;
      TF_RETURN_IF_ERROR(c->Multiply(c->Dim(c->input(1), 1), static_cast<int64_t>(res.size()),
                                     &width));
      c->set_output(0, c->Matrix(c->Dim(c->input(0), 0), width));
      return absl::OkStatus();
    });

REGISTER_OP("HashEncodeGrad")
    .Input("points: float")
    .Input("d_features: float")
    .Attr("resolutions: list(int)")
    .Attr("offsets: list(int)")
    .Attr("sizes: list(int)")
    .Attr("rows: int")
    .Output("d_table: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      int64_t rows;
      std::vector<int64_t> res;
      TF_RETURN_IF_ERROR(c->GetAttr("rows", &rows));
      TF_RETURN_IF_ERROR(c->GetAttr("resolutions", &res));
      shape_inference::DimensionHandle f;
      TF_RETURN_IF_ERROR(c->Divide(c->Dim(c->input(1), 1), static_cast<int64_t>(res.size()),
                                   true, &f));
      c->set_output(0, c->Matrix(rows, f));
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("HashEncode").Device(DEVICE_CPU), HashEncodeOp);
REGISTER_KERNEL_BUILDER(Name("HashEncodeGrad").Device(DEVICE_CPU), HashEncodeGradOp);
