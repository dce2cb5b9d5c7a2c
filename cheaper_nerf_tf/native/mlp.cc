// A small MLP as one op each way on the CPU (tiny-cuda-nn's fused MLP, for a CPU's
// caches): a block of points goes through every layer while it is in L1/L2, the bias
// and ReLU folded into each layer's loop, no [N, width] tensor written between layers.
// cheaper_nerf_tf/native/__init__.py's mlp() wraps it; the Keras layers are the
// reference (tests/test_native_mlp.py) and the fallback.
//
//   FusedMLP(x [N, D0], weights L x [D_i, D_i+1], biases L x [D_i+1]; keep, isa)
//     -> y [N, D_L], hidden [N, H] (keep) or [0, H]
//   FusedMLPGrad(x, weights, biases, dy [N, D_L], hidden [N, H] or [0, H]; isa)
//     -> dx [N, D0], d_weights L x [D_i, D_i+1], d_biases L x [D_i+1]
//
// Layers 0 .. L-2 are ReLU'd, the last is linear. hidden holds the hidden layers'
// activations side by side (H = D_1 + ... + D_L-1): with keep the backward reads them
// instead of computing the forward pass again (a trade of memory traffic for FLOPs).
// The weight gradients are summed per chunk of points (a fixed split of N, whatever the
// thread count) and the chunks in order, so one thread and many give the same bits.
//
// The inner loops (mlp_kernels.h, mlp_bf16.h; mlp_isa.h) are compiled once per instruction set, AVX-512,
// AVX2+FMA and portable (GCC's vector extensions: NEON on ARM, SSE on x86), and chosen
// when the op runs from what the CPU reports (isa "auto"), so a library built on one x86
// CPU runs on another. isa names one to test it; one the CPU lacks is refused.
// Every input is checked before it is read: shapes that chain, widths in [1, 1024],
// float32 (InvalidArgument names the input).

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <utility>
#include <vector>

#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>
#define CHEAPER_NERF_X86 1
#endif

#include "tf_op.h"

namespace {

constexpr int kPad = 16;     // floats a padded row is a multiple of (one AVX-512 vector)
constexpr int kBlock = 48;   // points a block: activations and weights stay in L1/L2
constexpr int kMaxWidth = 1024;
constexpr int kMaxLayers = 16;
constexpr int64_t kChunk = 512;  // at least this many points per weight-gradient partial
constexpr int64_t kMaxChunks = 64;

inline int Padded(int d) { return (d + kPad - 1) / kPad * kPad; }

// The network, its weights packed with zero-padded rows: w[i] [D_i, pad_i+1],
// wt[i] = w[i]^T [D_i+1, pad_i] (the backward pass's, for the input gradient), b[i]
// [pad_i+1].
struct Net {
  std::vector<int> dims, pad;
  std::vector<std::vector<float>> w, wt, b;
  int layers() const { return static_cast<int>(dims.size()) - 1; }
  int widest() const { return *std::max_element(pad.begin(), pad.end()); }
  int hidden() const {  // H: the hidden layers' widths
    int h = 0;
    for (int i = 1; i < layers(); ++i) h += dims[i];
    return h;
  }
};

#include "mlp_isa.h"

// The network from inputs 1 (weights) and 2 (biases), checked against x's width, packed;
// the transposes (wt) only for the backward pass, which alone reads them.
absl::Status ReadNet(OpKernelContext* ctx, int64_t in_width, bool transposes, Net* net) {
  using tensorflow::errors::InvalidArgument;
  tensorflow::OpInputList weights, biases;
  TF_RETURN_IF_ERROR(ctx->input_list("weights", &weights));
  TF_RETURN_IF_ERROR(ctx->input_list("biases", &biases));
  const int layers = weights.size();
  if (layers < 1 || layers > kMaxLayers || biases.size() != layers) {
    return InvalidArgument("between 1 and ", kMaxLayers, " layers, as many biases as "
                           "weights; got ", layers, " weights and ", biases.size(), " biases");
  }
  net->dims.assign(1, static_cast<int>(std::min<int64_t>(in_width, kMaxWidth + 1)));
  for (int i = 0; i < layers; ++i) {
    const Tensor& w = weights[i];
    if (w.dims() != 2 || w.dim_size(0) != net->dims[i]) {
      return InvalidArgument("weights[", i, "] must have shape [", net->dims[i],
                             ", *] (the previous width first), got ", w.shape().DebugString());
    }
    const int64_t out = w.dim_size(1);
    if (out < 1 || out > kMaxWidth || in_width < 1 || in_width > kMaxWidth) {
      return InvalidArgument("every width must lie in [1, ", kMaxWidth, "]: x has ", in_width,
                             ", weights[", i, "] gives ", out);
    }
    TF_RETURN_IF_ERROR(ExpectShape(biases[i], ("biases[" + std::to_string(i) + "]").c_str(),
                                   {out}));
    net->dims.push_back(static_cast<int>(out));
  }
  for (int d : net->dims) net->pad.push_back(Padded(d));
  for (int i = 0; i < layers; ++i) {
    const int din = net->dims[i], dout = net->dims[i + 1];
    const int pin = net->pad[i], pout = net->pad[i + 1];
    const float* w = weights[i].flat<float>().data();
    const float* b = biases[i].flat<float>().data();
    std::vector<float> packed(static_cast<size_t>(din) * pout, 0.0f);
    std::vector<float> bias(pout, 0.0f);
    for (int k = 0; k < din; ++k) std::copy(w + k * dout, w + (k + 1) * dout, &packed[k * pout]);
    std::copy(b, b + dout, bias.begin());
    net->w.push_back(std::move(packed));
    net->b.push_back(std::move(bias));
    if (!transposes) continue;
    std::vector<float> trans(static_cast<size_t>(dout) * pin, 0.0f);
    for (int k = 0; k < din; ++k) {
      for (int j = 0; j < dout; ++j) trans[j * pin + k] = w[k * dout + j];
    }
    net->wt.push_back(std::move(trans));
  }
  return absl::OkStatus();
}

// One block's scratch: the activations act[0 .. L] [kBlock, pad_i] and two gradient
// buffers [kBlock, widest].
struct Scratch {
  std::vector<float> memory;
  std::vector<float*> act;
  float *dz = nullptr, *dh = nullptr, *dx = nullptr;
  explicit Scratch(const Net& net) {
    size_t total = 3 * static_cast<size_t>(kBlock) * net.widest();
    for (int p : net.pad) total += static_cast<size_t>(kBlock) * p;
    memory.assign(total, 0.0f);
    float* at = memory.data();
    for (int p : net.pad) {
      act.push_back(at);
      at += static_cast<size_t>(kBlock) * p;
    }
    dz = at;
    dh = dz + kBlock * net.widest();
    dx = dh + kBlock * net.widest();
  }
};

// x [N, D0] (input 0) and the network after it, checked and packed (ReadNet).
absl::Status ReadInputs(OpKernelContext* ctx, bool transposes, Net* net) {
  TF_RETURN_IF_ERROR(ExpectShape(ctx->input(0), "x", {-1, -1}));
  return ReadNet(ctx, ctx->input(0).dim_size(1), transposes, net);
}

// The `hidden` input's check: [N, H] (kept activations) or [0, H] (recompute).
absl::Status ExpectHidden(const Tensor& t, int64_t n, int h) {
  if (t.dims() == 2 && t.dim_size(1) == h && (t.dim_size(0) == n || t.dim_size(0) == 0)) {
    return absl::OkStatus();
  }
  return tensorflow::errors::InvalidArgument("hidden must have shape [", n, ", ", h, "] or [0, ",
                                             h, "], got ", t.shape().DebugString());
}

class FusedMLPOp : public OpKernel {
 public:
  explicit FusedMLPOp(OpKernelConstruction* ctx) : OpKernel(ctx) {
    OP_REQUIRES_OK(ctx, ctx->GetAttr("keep", &keep_));
    OP_REQUIRES_OK(ctx, ChooseKernels(ctx, &kernels_));
    OP_REQUIRES(ctx, !(keep_ && kernels_.bf16),
                tensorflow::errors::InvalidArgument("keep is float32's (bf16 computes the "
                                                    "activations again in the backward pass)"));
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& x = ctx->input(0);
    Net net;
    OP_REQUIRES_OK(ctx, ReadInputs(ctx, /*transposes=*/false, &net));
    const int64_t n = x.dim_size(0);
    const int layers = net.layers(), h = net.hidden();
    Tensor *y = nullptr, *hidden = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({n, net.dims[layers]}), &y));
    OP_REQUIRES_OK(ctx, ctx->allocate_output(1, TensorShape({keep_ ? n : 0, h}), &hidden));
    const float* xs = x.flat<float>().data();
    float* ys = y->flat<float>().data();
    float* hs = hidden->flat<float>().data();
    const int64_t blocks = (n + kBlock - 1) / kBlock;
#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
    if (kernels_.bf16) {
      const bf16::Packed packed = bf16::Pack(net);
      ParallelFor(ctx, blocks, 50000, [&](int64_t begin, int64_t end) {
        bf16::ForwardBlocks(net, packed, xs, n, begin, end, ys);
      });
      return;
    }
#endif
    ParallelFor(ctx, blocks, 100000, [&](int64_t begin, int64_t end) {
      Scratch s(net);
      for (int64_t blk = begin; blk < end; ++blk) {
        const int64_t r0 = blk * kBlock;
        const int rows = static_cast<int>(std::min<int64_t>(kBlock, n - r0));
        const int d0 = net.dims[0], dl = net.dims[layers];
        const float* in = xs + r0 * d0;  // a whole block is read where it is
        if (rows < kBlock) {
          kernels_.copy_in(in, d0, d0, rows, s.act[0], net.pad[0]);
          in = s.act[0];
        }
        kernels_.forward(net, in, rows < kBlock ? net.pad[0] : d0, s.act.data(), layers);
        kernels_.copy_out(s.act[layers], net.pad[layers], rows, ys + r0 * dl, dl, dl);
        for (int i = 1, col = 0; keep_ && i < layers; col += net.dims[i], ++i) {
          kernels_.copy_out(s.act[i], net.pad[i], rows, hs + r0 * h + col, h, net.dims[i]);
        }
      }
    });
  }

 private:
  bool keep_ = false;
  Kernels kernels_{};
};

// Where a chunk's weight-gradient partials live: every layer's dW [pad_i, pad_i+1] then
// db [pad_i+1], padded, one such run of floats per chunk of points.
struct ChunkLayout {
  std::vector<size_t> w_at, b_at;  // each layer's offset in a chunk's run
  size_t per_chunk = 0;            // floats in a chunk's run
  int64_t chunks = 1, blocks = 0, blocks_per_chunk = 0;

  ChunkLayout(const Net& net, int64_t n) {
    for (int i = 0; i < net.layers(); ++i) {
      w_at.push_back(per_chunk);
      per_chunk += static_cast<size_t>(net.pad[i]) * net.pad[i + 1];
      b_at.push_back(per_chunk);
      per_chunk += net.pad[i + 1];
    }
    // a fixed split of N whatever the thread count, so one thread and many sum alike
    chunks = std::max<int64_t>(1, std::min<int64_t>(kMaxChunks, (n + kChunk - 1) / kChunk));
    blocks = (n + kBlock - 1) / kBlock;
    blocks_per_chunk = (blocks + chunks - 1) / chunks;
  }
};

class FusedMLPGradOp : public OpKernel {
 public:
  explicit FusedMLPGradOp(OpKernelConstruction* ctx) : OpKernel(ctx) {
    OP_REQUIRES_OK(ctx, ChooseKernels(ctx, &kernels_));
  }

  void Compute(OpKernelContext* ctx) override {
    const Tensor& x = ctx->input(0);
    Net net;
    OP_REQUIRES_OK(ctx, ReadInputs(ctx, /*transposes=*/true, &net));
    const int64_t n = x.dim_size(0);
    const int layers = net.layers(), h = net.hidden();
    const int first_dy = 1 + 2 * layers;  // inputs: x, L weights, L biases, dy, hidden
    const Tensor& dy = ctx->input(first_dy);
    const Tensor& hidden = ctx->input(first_dy + 1);
    OP_REQUIRES_OK(ctx, ExpectShape(dy, "dy", {n, net.dims[layers]}));
    OP_REQUIRES_OK(ctx, ExpectHidden(hidden, n, h));
    Tensor* dx = nullptr;
    OP_REQUIRES_OK(ctx, ctx->allocate_output(0, TensorShape({n, net.dims[0]}), &dx));

    const ChunkLayout layout(net, n);
    std::vector<float> partial(layout.per_chunk * layout.chunks, 0.0f);
    const Rows rows{x.flat<float>().data(), dy.flat<float>().data(),
                    hidden.flat<float>().data(), dx->flat<float>().data(), n,
                    hidden.dim_size(0) == n && n > 0 && layers > 1};
#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
    const bf16::Packed packed = kernels_.bf16 ? bf16::Pack(net) : bf16::Packed();
#else
    const int packed = 0;
#endif
    ParallelFor(ctx, layout.chunks, 1000000, [&](int64_t begin, int64_t end) {
      Scratch s(net);
      for (int64_t c = begin; c < end; ++c) {
        BackwardChunk(net, layout, rows, packed, c, &s, partial.data() + c * layout.per_chunk);
      }
    });
    OP_REQUIRES_OK(ctx, SumChunks(ctx, net, layout, partial));
  }

 private:
  // The rows the backward reads and writes: x [N, D0], dy [N, D_L], hidden [N, H] (when
  // kept), dx [N, D0].
  struct Rows {
    const float *x, *dy, *hidden;
    float* dx;
    int64_t n;
    bool kept;  // the forward kept the hidden activations
  };

  // Chunk c's blocks of points: dx written where its rows are, the weights' gradients
  // summed into the chunk's own partials (ChunkLayout).
  template <typename PackedNet>
  void BackwardChunk(const Net& net, const ChunkLayout& layout, const Rows& rows,
                     const PackedNet& packed, int64_t c, Scratch* s, float* mine) const {
    const int layers = net.layers(), h = net.hidden();
    std::vector<float*> dw(layers), db(layers);
    for (int i = 0; i < layers; ++i) {
      dw[i] = mine + layout.w_at[i];
      db[i] = mine + layout.b_at[i];
    }
    const int64_t first = c * layout.blocks_per_chunk;
    const int64_t last = std::min(layout.blocks, (c + 1) * layout.blocks_per_chunk);
#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
    if (kernels_.bf16) {  // the activations computed again, in bfloat16
      bf16::BackwardBlocks(net, packed, rows.x, rows.dy, rows.n, first, last, rows.dx,
                           dw.data(), db.data());
      return;
    }
#endif
    const int d0 = net.dims[0], dl = net.dims[layers];
    for (int64_t blk = first; blk < last; ++blk) {
      const int64_t r0 = blk * kBlock;
      const int m = static_cast<int>(std::min<int64_t>(kBlock, rows.n - r0));
      kernels_.copy_in(rows.x + r0 * d0, d0, d0, m, s->act[0], net.pad[0]);
      if (rows.kept) {
        for (int i = 1, col = 0; i < layers; col += net.dims[i], ++i) {
          kernels_.copy_in(rows.hidden + r0 * h + col, h, net.dims[i], m, s->act[i],
                           net.pad[i]);
        }
      } else {
        kernels_.forward(net, s->act[0], net.pad[0], s->act.data(), layers - 1);
      }
      kernels_.copy_in(rows.dy + r0 * dl, dl, dl, m, s->dz, net.pad[layers]);
      kernels_.backward(net, s->act.data(), m, s->dz, s->dh, s->dx, dw.data(), db.data());
      kernels_.copy_out(s->dx, net.pad[0], m, rows.dx + r0 * d0, d0, d0);
    }
  }

  // The chunks' partial sums, in chunk order, unpadded into d_weights and d_biases.
  static absl::Status SumChunks(OpKernelContext* ctx, const Net& net,
                                const ChunkLayout& layout, const std::vector<float>& partial) {
    tensorflow::OpOutputList d_weights, d_biases;
    TF_RETURN_IF_ERROR(ctx->output_list("d_weights", &d_weights));
    TF_RETURN_IF_ERROR(ctx->output_list("d_biases", &d_biases));
    for (int i = 0; i < net.layers(); ++i) {
      const int din = net.dims[i], dout = net.dims[i + 1], pout = net.pad[i + 1];
      Tensor *gw = nullptr, *gb = nullptr;
      TF_RETURN_IF_ERROR(d_weights.allocate(i, TensorShape({din, dout}), &gw));
      TF_RETURN_IF_ERROR(d_biases.allocate(i, TensorShape({dout}), &gb));
      float* w = gw->flat<float>().data();
      float* b = gb->flat<float>().data();
      std::fill(w, w + static_cast<size_t>(din) * dout, 0.0f);
      std::fill(b, b + dout, 0.0f);
      for (int64_t c = 0; c < layout.chunks; ++c) {
        const float* pw = partial.data() + c * layout.per_chunk + layout.w_at[i];
        const float* pb = partial.data() + c * layout.per_chunk + layout.b_at[i];
        for (int k = 0; k < din; ++k) {
          for (int j = 0; j < dout; ++j) w[k * dout + j] += pw[k * pout + j];
        }
        for (int j = 0; j < dout; ++j) b[j] += pb[j];
      }
    }
    return absl::OkStatus();
  }

  Kernels kernels_{};
};

}  // namespace

REGISTER_OP("FusedMLP")
    .Input("x: float")
    .Input("weights: L * float")
    .Input("biases: L * float")
    .Output("y: float")
    .Output("hidden: float")
    .Attr("L: int >= 1")
    .Attr("keep: bool = false")
    .Attr("isa: string = 'auto'")
    .Attr("bf16: bool = false")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      int layers;
      bool keep;
      TF_RETURN_IF_ERROR(c->GetAttr("L", &layers));
      TF_RETURN_IF_ERROR(c->GetAttr("keep", &keep));
      shape_inference::ShapeHandle x, w;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &x));
      shape_inference::DimensionHandle hidden = c->MakeDim(0);
      for (int i = 0; i < layers; ++i) {
        TF_RETURN_IF_ERROR(c->WithRank(c->input(1 + i), 2, &w));
        if (i + 1 < layers) TF_RETURN_IF_ERROR(c->Add(hidden, c->Dim(w, 1), &hidden));
      }
      c->set_output(0, c->Matrix(c->Dim(x, 0), c->Dim(w, 1)));
      c->set_output(1, c->Matrix(keep ? c->Dim(x, 0) : c->MakeDim(0), hidden));
      return absl::OkStatus();
    });

REGISTER_OP("FusedMLPGrad")
    .Input("x: float")
    .Input("weights: L * float")
    .Input("biases: L * float")
    .Input("dy: float")
    .Input("hidden: float")
    .Output("dx: float")
    .Output("d_weights: L * float")
    .Output("d_biases: L * float")
    .Attr("L: int >= 1")
    .Attr("isa: string = 'auto'")
    .Attr("bf16: bool = false")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      int layers;
      TF_RETURN_IF_ERROR(c->GetAttr("L", &layers));
      shape_inference::ShapeHandle x;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 2, &x));
      c->set_output(0, x);
      for (int i = 0; i < layers; ++i) {
        c->set_output(1 + i, c->input(1 + i));
        c->set_output(1 + layers + i, c->input(1 + layers + i));
      }
      return absl::OkStatus();
    });

REGISTER_KERNEL_BUILDER(Name("FusedMLP").Device(DEVICE_CPU), FusedMLPOp);
REGISTER_KERNEL_BUILDER(Name("FusedMLPGrad").Device(DEVICE_CPU), FusedMLPGradOp);
