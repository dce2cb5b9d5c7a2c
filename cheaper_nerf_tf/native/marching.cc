// Grid-following samples on the CPU: rendering/marching.py's march() and pool() as one
// op (march_pooled).
//
//   March(origins [R, 3], directions [R, 3], near [R], far [R], dt [R], count [R] int32,
//         occupied [C] bool, lower [3], upper [3], cell_size [3], seed [2] int64,
//         pool [] int32, budget [] int32)
//     -> ray_ids [G] int32, t_starts [G], t_ends [G], t_points [G], points [G, 3],
//        order [G], candidate [G] int32 (the pooled groups, as pool() gives them),
//        samples [] int32 (K, the kept samples before pooling), factor [] int32
//
// The factor is pool, or with budget > 0 pool * max(1, ceil(K / (pool budget))), as
// march_pooled computes it; a group is `factor` consecutive kept samples of a ray that
// never spans an empty gap, its interval [first start, last end], its point and
// parameter the members' means (summed in order: the TF path's segment_mean may sum in
// another order, so those two differ from it by round-off). With factor 1 the groups
// are the kept samples themselves.
//
// Ray r's candidates are i = 0 .. count_r - 1: [t0, t1] = [near + i dt, min(t0 + dt, far)],
// the point at t0 + (t1 - t0) u (u = 0.5, or with attr jitter a uniform draw from a
// counter-based hash of (seed, r, i): explicit and repeatable, but not the numbers of
// TF's stateless_uniform), kept where it lies in an occupied cell of the box and t1 > t0.
// The float32 operations are those of the TF path, in its order (the library is built
// with -ffp-contract=off), so that without jitter both keep the same samples
// (tests/test_native.py). One pass over the candidates, parallel over rays, where the TF
// path materialises a dozen [candidates] tensors.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <map>
#include <memory>
#include <utility>
#include <vector>

#include "tf_op.h"

namespace {

#include "march_pool.h"
#include "march_walk.h"

// The largest grid (2048^3 cells: 8 GiB of bools) and candidates per ray the op accepts.
constexpr int kMaxRes = 2048;
constexpr int32_t kMaxCount = 1 << 24;

class MarchOp : public OpKernel {
 public:
  explicit MarchOp(OpKernelConstruction* ctx) : OpKernel(ctx) {
    OP_REQUIRES_OK(ctx, ctx->GetAttr("resolution", &res_));
    OP_REQUIRES_OK(ctx, ctx->GetAttr("jitter", &jitter_));
    OP_REQUIRES(ctx, res_ >= 1 && res_ <= kMaxRes,
                tensorflow::errors::InvalidArgument("resolution = ", res_, " must lie in [1, ",
                                                    kMaxRes, "]"));
  }

  // InvalidArgument unless every input has its shape and value range (see the header)
  absl::Status CheckInputs(OpKernelContext* ctx) const {
    using tensorflow::errors::InvalidArgument;
    const Tensor& o_t = ctx->input(0);
    TF_RETURN_IF_ERROR(ExpectShape(o_t, "origins", {-1, 3}));
    const int64_t rays = o_t.dim_size(0);
    if (rays > INT32_MAX) return InvalidArgument("at most 2^31 - 1 rays, got ", rays);
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(1), "directions", {rays, 3}));
    const char* per_ray[] = {"near", "far", "dt", "count"};
    for (int k = 2; k < 6; ++k) {
      TF_RETURN_IF_ERROR(ExpectShape(ctx->input(k), per_ray[k - 2], {rays}));
    }
    const int64_t cells = static_cast<int64_t>(res_) * res_ * res_;
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(6), "occupied (resolution^3 cells)", {cells}));
    const char* box[] = {"lower", "upper", "cell_size"};
    for (int k = 7; k < 10; ++k) TF_RETURN_IF_ERROR(ExpectShape(ctx->input(k), box[k - 7], {3}));
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(10), "seed", {2}));
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(11), "pool", {}));
    TF_RETURN_IF_ERROR(ExpectShape(ctx->input(12), "budget", {}));
    const float* lo = ctx->input(7).flat<float>().data();
    const float* hi = ctx->input(8).flat<float>().data();
    const float* cell = ctx->input(9).flat<float>().data();
    for (int a = 0; a < 3; ++a) {
      if (!(Finite(lo[a]) && Finite(hi[a]) && lo[a] < hi[a]))
        return InvalidArgument("lower and upper must be finite with lower < upper, got axis ",
                               a, ": ", lo[a], " and ", hi[a]);
      if (!(Finite(cell[a]) && cell[a] > 0.0f))
        return InvalidArgument("cell_size must be finite and > 0, got ", cell[a], " on axis ",
                               a);
    }
    const int32_t pool = ctx->input(11).scalar<int32_t>()();
    const int32_t budget = ctx->input(12).scalar<int32_t>()();
    if (pool < 1) return InvalidArgument("pool = ", pool, " must be >= 1");
    if (budget < 0) return InvalidArgument("budget = ", budget, " must be >= 0 (0: no bound)");
    const int32_t* count = ctx->input(5).flat<int32_t>().data();
    for (int64_t r = 0; r < rays; ++r) {
      if (count[r] > kMaxCount)
        return InvalidArgument("count[", r, "] = ", count[r], " candidates: at most ",
                               kMaxCount, " a ray (a larger step, or fewer samples)");
    }
    return absl::OkStatus();
  }

  void Compute(OpKernelContext* ctx) override {
    OP_REQUIRES_OK(ctx, CheckInputs(ctx));
    const Walk walk = WalkOf(ctx);
    const int64_t pool = ctx->input(11).scalar<int32_t>()();
    const int64_t budget = ctx->input(12).scalar<int32_t>()();
    // One walk of each ray. Without a budget the factor is pool, known before the walk,
    // and each ray's kept samples are pooled as they are found, so the unpooled samples
    // are never written (a full view's tens of millions). With a budget the count of kept
    // samples fixes the factor: the walk keeps them (a training batch's, as the TF path's
    // march() does) and a second pass over them pools. Each shard (a contiguous range of
    // rays) fills its own buffer; the buffers, in ray order, are then copied into the
    // outputs.
    std::map<int64_t, Buffer> shards;  // by first ray
    std::map<int64_t, Found> found;    // by first ray (with a budget)
    WalkRays(ctx, walk, pool, budget, &shards, &found);
    int64_t samples = 0;
    for (const auto& kv : shards) samples += kv.second.samples;
    for (const auto& kv : found) samples += kv.second.size();
    OP_REQUIRES(ctx, samples <= INT32_MAX,
                tensorflow::errors::InvalidArgument(samples, " kept samples: more than 2^31 - 1;"
                                                    " march fewer rays at a time"));
    // marching.march_pooled's factor: k, or k m with m = ceil(K / (k budget)) >= 1
    const int64_t factor = std::min<int64_t>(
        INT32_MAX, budget > 0 ? pool * std::max<int64_t>(1, (samples + pool * budget - 1) /
                                                              (pool * budget))
                              : pool);
    if (budget > 0) PoolFound(ctx, found, walk.count, factor, &shards);
    WriteGroups(ctx, shards, samples, factor);
  }

 private:
  // The walk over the op's inputs (CheckInputs has accepted them).
  Walk WalkOf(OpKernelContext* ctx) const {
    const int64_t* seed = ctx->input(10).flat<int64_t>().data();
    const uint64_t key = SplitMix(static_cast<uint64_t>(seed[0]) * 0x100000001B3ull ^
                                  static_cast<uint64_t>(seed[1]));
    auto floats = [ctx](int i) { return ctx->input(i).flat<float>().data(); };
    return Walk{floats(0), floats(1), floats(2), floats(3), floats(4),
                ctx->input(5).flat<int32_t>().data(), ctx->input(6).flat<bool>().data(),
                floats(7), floats(8), floats(9), res_, jitter_, key};
  }

  // Every ray walked once, in parallel over rays: pooled by `pool` as found into
  // shards, or with a budget (> 0) kept unpooled into found.
  static void WalkRays(OpKernelContext* ctx, const Walk& walk, int64_t pool, int64_t budget,
                       std::map<int64_t, Buffer>* shards, std::map<int64_t, Found>* found) {
    const int32_t* count = walk.count;
    tensorflow::mutex mu;
    ParallelFor(ctx, ctx->input(0).dim_size(0), 4000, [&](int64_t begin, int64_t end) {
      Buffer b;
      Found f;
      if (budget > 0) {  // room for every candidate, up to 2^20 samples (then it grows)
        int64_t candidates = 0;
        for (int64_t r = begin; r < end; ++r) candidates += std::max(count[r], 0);
        f.Reserve(std::min<int64_t>(candidates, 1 << 20));
        f.ends.reserve(end - begin);
      }
      for (int64_t r = begin; r < end; ++r) {
        if (budget > 0) {
          walk.Visit(r, [&](int32_t i, float t0, float t1, float tp, const float* p) {
            f.Add({i, t0, t1, tp, {p[0], p[1], p[2]}});
          });
          f.ends.push_back(f.size());
          continue;
        }
        Pooler group(&b, pool, static_cast<int32_t>(r), count[r]);
        walk.Visit(r, [&](int32_t i, float t0, float t1, float tp, const float* p) {
          group.Add(i, t0, t1, tp, p);
          ++b.samples;
        });
        group.Close();
      }
      tensorflow::mutex_lock lock(mu);
      if (budget > 0) {
        found->emplace(begin, std::move(f));
      } else {
        shards->emplace(begin, std::move(b));
      }
    });
  }

  // The kept samples of each shard in found pooled by `factor` into shards.
  static void PoolFound(OpKernelContext* ctx, const std::map<int64_t, Found>& found,
                        const int32_t* count, int64_t factor,
                        std::map<int64_t, Buffer>* shards) {
    std::vector<std::pair<int64_t, const Found*>> ordered;
    for (const auto& kv : found) ordered.emplace_back(kv.first, &kv.second);
    tensorflow::mutex mu;
    ParallelFor(ctx, static_cast<int64_t>(ordered.size()), 100000,
                [&](int64_t begin, int64_t end) {
      for (int64_t j = begin; j < end; ++j) {
        const int64_t first = ordered[j].first;
        const Found& f = *ordered[j].second;
        Buffer b;  // about a group per factor samples, and a few a ray more
        b.Reserve(f.size() / factor + 2 * static_cast<int64_t>(f.ends.size()));
        int64_t s = 0;
        for (size_t k = 0; k < f.ends.size(); ++k) {
          const int64_t r = first + static_cast<int64_t>(k);
          Pooler group(&b, factor, static_cast<int32_t>(r), count[r]);
          for (; s < f.ends[k]; ++s) {
            const Found::Sample& x = f[s];
            group.Add(x.i, x.t0, x.t1, x.tp, x.p);
          }
          group.Close();
        }
        tensorflow::mutex_lock lock(mu);
        shards->emplace(first, std::move(b));
      }
    });
  }

  // The shards' groups, in ray order, as the op's outputs, with the counts.
  static void WriteGroups(OpKernelContext* ctx, const std::map<int64_t, Buffer>& shards,
                          int64_t samples, int64_t factor) {
    int64_t total = 0;
    std::vector<std::pair<int64_t, const Buffer*>> parts;  // (output offset, buffer)
    for (const auto& kv : shards) {
      parts.emplace_back(total, &kv.second);
      total += static_cast<int64_t>(kv.second.ray.size());
    }
    Tensor* out[9];
    for (int j = 0; j < 9; ++j) {
      TensorShape shape = j == 4 ? TensorShape({total, 3})
                                 : (j >= 7 ? TensorShape({}) : TensorShape({total}));
      OP_REQUIRES_OK(ctx, ctx->allocate_output(j, shape, &out[j]));
    }
    out[7]->scalar<int32_t>()() = static_cast<int32_t>(samples);
    out[8]->scalar<int32_t>()() = static_cast<int32_t>(factor);
    for (const auto& part : parts) {
      const int64_t j = part.first;
      const Buffer& b = *part.second;
      const size_t n = b.ray.size();
      std::copy(b.ray.begin(), b.ray.end(), out[0]->flat<int32_t>().data() + j);
      std::copy(b.t0.begin(), b.t0.end(), out[1]->flat<float>().data() + j);
      std::copy(b.t1.begin(), b.t1.end(), out[2]->flat<float>().data() + j);
      std::copy(b.tp.begin(), b.tp.end(), out[3]->flat<float>().data() + j);
      std::copy(b.p.begin(), b.p.begin() + 3 * n, out[4]->flat<float>().data() + 3 * j);
      std::copy(b.order.begin(), b.order.end(), out[5]->flat<float>().data() + j);
      std::copy(b.cand.begin(), b.cand.end(), out[6]->flat<int32_t>().data() + j);
    }
  }

  int res_ = 1;
  bool jitter_ = false;
};

}  // namespace

REGISTER_OP("March")
    .Input("origins: float")
    .Input("directions: float")
    .Input("near: float")
    .Input("far: float")
    .Input("dt: float")
    .Input("count: int32")
    .Input("occupied: bool")
    .Input("lower: float")
    .Input("upper: float")
    .Input("cell_size: float")
    .Input("seed: int64")
    .Input("pool: int32")
    .Input("budget: int32")
    .Attr("resolution: int")
    .Attr("jitter: bool")
    .Output("ray_ids: int32")
    .Output("t_starts: float")
    .Output("t_ends: float")
    .Output("t_points: float")
    .Output("points: float")
    .Output("order: float")
    .Output("candidate: int32")
    .Output("samples: int32")
    .Output("factor: int32")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      auto k = c->UnknownDim();
      for (int i : {0, 1, 2, 3, 5, 6}) c->set_output(i, c->Vector(k));
      c->set_output(4, c->Matrix(k, 3));
      c->set_output(7, c->Scalar());
      c->set_output(8, c->Scalar());
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("March").Device(DEVICE_CPU), MarchOp);
