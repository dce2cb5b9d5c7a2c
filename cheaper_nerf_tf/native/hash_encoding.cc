// The multiresolution hash encoding (Instant-NGP) on the CPU: forward and backward, as
// TensorFlow ops. cheaper_nerf_tf/native/__init__.py builds this file with tf.sysconfig's
// flags and loads it; fields/hash_encoding.py holds the pure-TF path these ops are tested
// against (tests/test_native.py, tests/test_native_fuzz.py) and fall back to.
//
//   HashEncode(points [N, 3] in [0, 1]^3, table [rows, F]) -> features [N, L F]
//   HashEncodeGrad(points [N, 3], d_features [N, L F]) -> d_table [rows, F]
//
// Level l has resolution N_l, its rows start at offsets[l] and number sizes[l]; a level
// is hashed when its (N_l + 1)^3 corners do not fit in sizes[l] (then sizes[l] is a power
// of 2), as in level_sizes(). Corner weights and indices follow HashEncoding.call
// exactly (same float32 operations), so the two differ only in the order of the
// 8-corner sum. A coordinate is clamped onto [0, 1] and NaN reads as 0, as
// HashEncoding.call clamps it: no input value can index outside a level's rows.
//
// Every input and attribute is checked before memory is touched (ReadLevels, Compute):
// levels in order and disjoint (the backward pass writes them from separate threads),
// hashed sizes powers of 2, the table (or `rows`) holding every level; the backward's
// `rows`, which sizes its output, at most kMaxGradFloats floats with F before anything
// is allocated.
//
// Why level-major loops: one level's table (2^15 x 2 floats = 256 KiB) stays in the L2
// cache while a block of points is looked up in it. The backward pass is parallel over
// levels, whose rows are disjoint, so its scatter-add needs no atomics. The loops
// themselves (a block's corners computed as vectors, then read or added) are in
// hash_kernels.h; F outside 1, 2, 4, 8, or a table past 2^31 rows, takes the scalar loop
// (hash::ScalarCorners) they are tested against.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "hash_kernels.h"
#include "tf_op.h"

namespace {

using hash::kBlock;
using hash::Level;
using hash::ScalarCorners;

// Bounds that keep every index computation inside int64 (and a level's corner count,
// (N + 1)^3, representable).
constexpr int64_t kMaxRes = int64_t{1} << 20;
constexpr int64_t kMaxRows = int64_t{1} << 40;
// The largest table gradient the backward allocates (4 GiB of floats): `rows` is an
// attribute, not the size of a tensor that exists, so a count near any integer's limit
// must be refused rather than allocated and zeroed (a table of 16 levels of 2^19 rows
// and 8 features is 2^26 floats)
constexpr int64_t kMaxGradFloats = int64_t{1} << 30;

// The levels from the op's attributes, checked: InvalidArgument names the attribute.
void ReadLevels(OpKernelConstruction* ctx, std::vector<Level>* levels) {
  using tensorflow::errors::InvalidArgument;
  std::vector<int64_t> res, offsets, sizes;
  OP_REQUIRES_OK(ctx, ctx->GetAttr("resolutions", &res));
  OP_REQUIRES_OK(ctx, ctx->GetAttr("offsets", &offsets));
  OP_REQUIRES_OK(ctx, ctx->GetAttr("sizes", &sizes));
  OP_REQUIRES(ctx, !res.empty() && res.size() == offsets.size() && res.size() == sizes.size(),
              InvalidArgument("resolutions, offsets and sizes need one entry per level "
                              "(at least one), got ", res.size(), ", ", offsets.size(),
                              " and ", sizes.size()));
  int64_t end = 0;  // the first row after the previous level
  for (size_t l = 0; l < res.size(); ++l) {
    OP_REQUIRES(ctx, res[l] >= 1 && res[l] <= kMaxRes,
                InvalidArgument("resolutions[", l, "] = ", res[l], " must lie in [1, ",
                                kMaxRes, "]"));
    OP_REQUIRES(ctx, sizes[l] >= 1 && sizes[l] <= kMaxRows,
                InvalidArgument("sizes[", l, "] = ", sizes[l], " must lie in [1, ", kMaxRows,
                                "]"));
    OP_REQUIRES(ctx, offsets[l] >= end && offsets[l] <= kMaxRows,
                InvalidArgument("offsets[", l, "] = ", offsets[l], " must be at least ", end,
                                " (levels in order, each after the last one's rows) and at "
                                "most ", kMaxRows));
    const int64_t n = res[l] + 1;
    const bool hashed = n * n * n > sizes[l];  // n <= 2^20 + 1: n^3 fits in int64
    OP_REQUIRES(ctx, !hashed || (sizes[l] & (sizes[l] - 1)) == 0,
                InvalidArgument("sizes[", l, "] = ", sizes[l], " must be a power of 2: level ",
                                l, "'s ", n, "^3 corners do not fit, so it is hashed"));
    levels->push_back({static_cast<float>(res[l]), offsets[l], sizes[l], n, hashed});
    end = offsets[l] + sizes[l];
  }
}

// The first table row after every level.
inline int64_t RowsUsed(const std::vector<Level>& levels) {
  return levels.empty() ? 0 : levels.back().offset + levels.back().size;
}

// n points' clamped coordinates as three arrays (hash::CornersOf's input).
inline void ClampBlock(const float* p, int64_t n, float* x, float* y, float* z) {
  for (int64_t i = 0; i < n; ++i) {
    x[i] = hash::Clamp01(p[3 * i]);
    y[i] = hash::Clamp01(p[3 * i + 1]);
    z[i] = hash::Clamp01(p[3 * i + 2]);
  }
}

class HashEncodeOp : public OpKernel {
 public:
  explicit HashEncodeOp(OpKernelConstruction* ctx) : OpKernel(ctx) { ReadLevels(ctx, &levels_); }

  // Points [b0, b1) in blocks of kBlock, level by level; kF = 0: F at run time (f), the
  // scalar loop.
  template <int kF>
  void EncodeBlocks(const float* p, const float* t, float* o, int64_t b0, int64_t b1,
                    int64_t width, int64_t f) const {
    alignas(64) float x[kBlock], y[kBlock], z[kBlock];
    hash::Corners corners;
    for (int64_t s = b0; s < b1; s += kBlock) {
      const int n = static_cast<int>(std::min<int64_t>(kBlock, b1 - s));
      ClampBlock(p + 3 * s, n, x, y, z);
      for (size_t l = 0; l < levels_.size(); ++l) {
        const Level& lv = levels_[l];
        if constexpr (kF > 0) {
          if (hash::NarrowRows(lv)) {
            hash::CornersOf(x, y, z, n, lv, &corners);
            hash::Gather<kF>(corners, n, t, o + s * width + l * f, width);
            continue;
          }
        }
        for (int64_t i = s; i < s + n; ++i) {
          int64_t rows[8];
          float w[8];
          ScalarCorners(p + 3 * i, lv, rows, w);
          float* dst = o + i * width + l * f;
          for (int64_t k = 0; k < f; ++k) dst[k] = 0.0f;
          for (int c = 0; c < 8; ++c) {
            const float* src = t + rows[c] * f;
            for (int64_t k = 0; k < f; ++k) dst[k] += w[c] * src[k];
          }
        }
      }
    }
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& points = ctx->input(0);
    const Tensor& table = ctx->input(1);
    OP_REQUIRES_OK(ctx, ExpectShape(points, "points", {-1, 3}));
    OP_REQUIRES_OK(ctx, ExpectShape(table, "table", {-1, -1}));
    const int64_t n = points.dim_size(0), f = table.dim_size(1);
    const int64_t num_levels = static_cast<int64_t>(levels_.size());
    OP_REQUIRES(ctx, f >= 1,
                tensorflow::errors::InvalidArgument("table must have at least one feature "
                                                    "column, got ", table.shape().DebugString()));
    OP_REQUIRES(ctx, RowsUsed(levels_) <= table.dim_size(0),
                tensorflow::errors::InvalidArgument(
                    "table has ", table.dim_size(0), " rows, fewer than the ",
                    RowsUsed(levels_), " its levels address (offsets + sizes)"));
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
    ParallelFor(ctx, blocks, kBlock * num_levels * 100, work);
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
    OP_REQUIRES(ctx, rows_ >= 0 && rows_ <= kMaxGradFloats,
                tensorflow::errors::InvalidArgument("rows = ", rows_, " must lie in [0, ",
                                                    kMaxGradFloats, "]"));
  }

  // d[rows of lv] += the corners' weights times g[i * width + k] for every point i < n;
  // x, y, z [n]: the points' clamped coordinates (ClampBlock, once for every level).
  template <int kF>
  static void ScatterLevel(const float* x, const float* y, const float* z, const float* g,
                           int64_t n, int64_t width, const Level& lv, float* d) {
    hash::Corners corners;
    for (int64_t s = 0; s < n; s += kBlock) {
      const int m = static_cast<int>(std::min<int64_t>(kBlock, n - s));
      hash::CornersOf(x + s, y + s, z + s, m, lv, &corners);
      hash::Scatter<kF>(corners, m, g + s * width, width, d);
    }
  }

  static void ScalarScatterLevel(const float* p, const float* g, int64_t n, int64_t width,
                                 int64_t f, const Level& lv, float* d) {
    for (int64_t i = 0; i < n; ++i) {
      int64_t rows[8];
      float w[8];
      ScalarCorners(p + 3 * i, lv, rows, w);
      const float* src = g + i * width;
      for (int c = 0; c < 8; ++c) {
        float* dst = d + rows[c] * f;
        for (int64_t k = 0; k < f; ++k) dst[k] += w[c] * src[k];
      }
    }
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& points = ctx->input(0);
    const Tensor& grad = ctx->input(1);
    const int64_t num_levels = static_cast<int64_t>(levels_.size());
    OP_REQUIRES_OK(ctx, ExpectShape(points, "points", {-1, 3}));
    OP_REQUIRES_OK(ctx, ExpectShape(grad, "d_features", {points.dim_size(0), -1}));
    OP_REQUIRES(ctx, grad.dim_size(1) >= num_levels && grad.dim_size(1) % num_levels == 0,
                tensorflow::errors::InvalidArgument(
                    "d_features must be [N, L F] with L = ", num_levels, " levels and F >= 1, "
                    "got ", grad.shape().DebugString()));
    const int64_t used = RowsUsed(levels_);
    OP_REQUIRES(ctx, rows_ >= used,
                tensorflow::errors::InvalidArgument("rows = ", rows_, " is fewer than the ",
                                                    used, " rows the levels address"));
    const int64_t n = points.dim_size(0), f = grad.dim_size(1) / num_levels;
    // f is a dimension of d_features, which may hold no element (N = 0) at any width
    OP_REQUIRES(ctx, f <= kMaxGradFloats && rows_ * f <= kMaxGradFloats,  // both <= 2^30
                tensorflow::errors::InvalidArgument(
                    "rows x F = ", rows_, " x ", f, " must be at most ", kMaxGradFloats,
                    " floats"));
    Tensor* out = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({rows_, f}), &out));
    const float* p = points.flat<float>().data();
    const float* g = grad.flat<float>().data();
    float* d = out->flat<float>().data();
    const int64_t width = num_levels * f;
    // rows that belong to no level (gaps between levels, rows past the last) stay zero;
    // each level's own rows are zeroed by the thread that accumulates them
    int64_t gap = 0;
    for (const Level& lv : levels_) {
      std::memset(d + gap * f, 0, sizeof(float) * (lv.offset - gap) * f);
      gap = lv.offset + lv.size;
    }
    std::memset(d + used * f, 0, sizeof(float) * (rows_ - used) * f);
    // the block loops' coordinates, clamped once for all levels (F 1, 2, 4 or 8)
    std::vector<float> xyz(f == 1 || f == 2 || f == 4 || f == 8 ? 3 * n : 0);
    const float *x = xyz.data(), *y = x + n, *z = y + n;
    if (!xyz.empty()) ClampBlock(p, n, xyz.data(), xyz.data() + n, xyz.data() + 2 * n);
    auto work = [&](int64_t begin, int64_t end) {
      for (int64_t l = begin; l < end; ++l) {
        const Level& lv = levels_[l];
        std::memset(d + lv.offset * f, 0, sizeof(float) * lv.size * f);
        switch (hash::NarrowRows(lv) ? f : 0) {
          case 1: ScatterLevel<1>(x, y, z, g + l, n, width, lv, d); break;
          case 2: ScatterLevel<2>(x, y, z, g + l * 2, n, width, lv, d); break;
          case 4: ScatterLevel<4>(x, y, z, g + l * 4, n, width, lv, d); break;
          case 8: ScatterLevel<8>(x, y, z, g + l * 8, n, width, lv, d); break;
          default: ScalarScatterLevel(p, g + l * f, n, width, f, lv, d);
        }
      }
    };
    ParallelFor(ctx, num_levels, std::max<int64_t>(n, 1) * 100, work);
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
      shape_inference::ShapeHandle points, table;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &points));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(1), 2, &table));
      shape_inference::DimensionHandle width;
      TF_RETURN_IF_ERROR(c->Multiply(c->Dim(table, 1), static_cast<int64_t>(res.size()),
                                     &width));
      c->set_output(0, c->Matrix(c->Dim(points, 0), width));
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
      if (rows < 0 || res.empty()) {
        return tensorflow::errors::InvalidArgument("rows must be >= 0 and resolutions "
                                                   "non-empty, got rows = ", rows, " and ",
                                                   res.size(), " levels");
      }
      shape_inference::ShapeHandle points, grad;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &points));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(1), 2, &grad));
      shape_inference::DimensionHandle f;
      TF_RETURN_IF_ERROR(c->Divide(c->Dim(grad, 1), static_cast<int64_t>(res.size()),
                                   true, &f));
      c->set_output(0, c->Matrix(rows, f));
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("HashEncode").Device(DEVICE_CPU), HashEncodeOp);
REGISTER_KERNEL_BUILDER(Name("HashEncodeGrad").Device(DEVICE_CPU), HashEncodeGradOp);
