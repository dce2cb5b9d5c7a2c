// The fused MLP in bfloat16 with float32 accumulation (AVX512-BF16's VDPBF16PS: 32
// bfloat16 products a vector, summed in pairs into 16 float32 lanes, twice float32 FMA's
// rate). Included by mlp.cc inside an avx512bf16 target region, after the avx512
// namespace (it uses avx512::S for the float32 parts: biases, gradients, copies).
//
// The layouts pair what VDPBF16PS sums: a 32-bit lane holds two bfloat16, the lower
// first. Weights pair along their input (w2 [pad_i / 2, pad_i+1]); their transposes
// along the output (wt2 [pad_i+1 / 2, pad_i]); for the weight gradient, activations
// and output gradients pair along the block's rows (rows 2p and 2p + 1). Activations
// between layers are bfloat16 [kBlock, pad_i]; sums, biases, the last layer's output
// and every gradient handed on are float32, as under Keras's mixed_bfloat16 policy,
// which rounds the same operands (inputs, weights and activations) to bfloat16.

using F = avx512::S;
using Bits = __m512i;

inline uint16_t ToBf16(float f) {  // round to nearest even, as VCVTNEPS2BF16
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40);
  return static_cast<uint16_t>((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
}

// 16 floats -> 16 bfloat16, and back (exact).
inline __m256i Narrow(__m512 v) { return (__m256i)_mm512_cvtneps_pbh(v); }
inline __m512 Widen(__m256i h) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}
// Two rows' 16 floats each -> 16 lanes of (a_j, b_j) bfloat16 pairs.
inline Bits PairRows(__m512 a, __m512 b) {
  return _mm512_or_si512(_mm512_cvtepu16_epi32(Narrow(a)),
                         _mm512_slli_epi32(_mm512_cvtepu16_epi32(Narrow(b)), 16));
}
inline __m512 Dot(__m512 acc, Bits a, Bits b) {
  return _mm512_dpbf16_ps(acc, (__m512bh)a, (__m512bh)b);
}

// The weights as bfloat16 pairs: w2[i] [pad_i / 2, pad_i+1] from w[i] [D_i, pad_i+1],
// wt2[i] [pad_i+1 / 2, pad_i] from wt[i] [D_i+1, pad_i] (rows past D zero).
struct Packed {
  std::vector<std::vector<uint32_t>> w2, wt2;
};

inline void PairUp(const std::vector<float>& m, int rows, int cols, std::vector<uint32_t>* out,
                   int padded_rows) {
  out->assign(static_cast<size_t>(padded_rows / 2) * cols, 0u);
  for (int k = 0; k < rows; ++k) {
    for (int j = 0; j < cols; ++j) {
      (*out)[(k / 2) * cols + j] |= static_cast<uint32_t>(ToBf16(m[k * cols + j])) << (16 * (k & 1));
    }
  }
}

inline Packed Pack(const Net& net) {
  Packed p;
  for (int i = 0; i < net.layers(); ++i) {
    p.w2.emplace_back();
    PairUp(net.w[i], net.dims[i], net.pad[i + 1], &p.w2.back(), net.pad[i]);
    if (net.wt.empty()) continue;  // the forward pass's net: no transposes
    p.wt2.emplace_back();
    PairUp(net.wt[i], net.dims[i + 1], net.pad[i], &p.wt2.back(), net.pad[i + 1]);
  }
  return p;
}

// R rows of C (T vectors from the tile) = A [R, 2 pairs] W2 [pairs, n] (+ bias), ReLU'd
// when relu; into bfloat16 c16 or float32 c32 (one of them null).
template <int T, int R>
__attribute__((noinline)) void Tile16(const uint16_t* a, int lda, int pairs, const uint32_t* w, int ldw,
                   const float* bias, bool relu, uint16_t* c16, float* c32, int ldc) {
  __m512 acc[R][T];
  for (int t = 0; t < T; ++t) {
    const __m512 b = bias ? F::Load(bias + t * 16) : F::Zero();
    for (int r = 0; r < R; ++r) acc[r][t] = b;
  }
  for (int kk = 0; kk < pairs; ++kk) {
    Bits wv[T];
    for (int t = 0; t < T; ++t) wv[t] = _mm512_loadu_si512(w + kk * ldw + t * 16);
    for (int r = 0; r < R; ++r) {
      uint32_t pair;
      std::memcpy(&pair, a + r * lda + 2 * kk, 4);
      const Bits av = _mm512_set1_epi32(static_cast<int>(pair));
      for (int t = 0; t < T; ++t) acc[r][t] = Dot(acc[r][t], av, wv[t]);
    }
  }
  for (int r = 0; r < R; ++r) {
    for (int t = 0; t < T; ++t) {
      const __m512 v = relu ? F::Relu(acc[r][t]) : acc[r][t];
      if (c16) {
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(c16 + r * ldc + t * 16), Narrow(v));
      } else {
        F::Store(c32 + r * ldc + t * 16, v);
      }
    }
  }
}

template <int T>
inline void Tiles16(const uint16_t* a, int lda, int pairs, const uint32_t* w, int ldw,
                    const float* bias, bool relu, uint16_t* c16, float* c32, int ldc) {
  constexpr int R = RowsFor(T);
  for (int r = 0; r < kBlock; r += R) {
    Tile16<T, R>(a + r * lda, lda, pairs, w, ldw, bias, relu, c16 ? c16 + r * ldc : nullptr,
                 c32 ? c32 + r * ldc : nullptr, ldc);
  }
}

// C [kBlock, n] = A [kBlock, k] W (+ bias) for bfloat16 A and paired W2 [k / 2, n].
inline void Gemm16(const uint16_t* a, int lda, int k, const uint32_t* w, int n,
                   const float* bias, bool relu, uint16_t* c16, float* c32) {
  const int pairs = (k + 1) / 2, vectors = n / 16;
  for (int v = 0; v < vectors; v += 4) {
    const int off = v * 16;
    const float* b = bias ? bias + off : nullptr;
    uint16_t* o16 = c16 ? c16 + off : nullptr;
    float* o32 = c32 ? c32 + off : nullptr;
    switch (std::min(4, vectors - v)) {
      case 4: Tiles16<4>(a, lda, pairs, w + off, n, b, relu, o16, o32, n); break;
      case 3: Tiles16<3>(a, lda, pairs, w + off, n, b, relu, o16, o32, n); break;
      case 2: Tiles16<2>(a, lda, pairs, w + off, n, b, relu, o16, o32, n); break;
      default: Tiles16<1>(a, lda, pairs, w + off, n, b, relu, o16, o32, n); break;
    }
  }
}

// dW [KR from k0, T vectors] += sum over row pairs p of H2 [p, k] . DZ2 [p, j].
template <int T, int KR>
__attribute__((noinline)) void WeightTile16(const uint32_t* h2, int ldh, int k0, const uint32_t* dz2, int ldz,
                         int pairs, float* dw, int ldw) {
  __m512 acc[KR][T];
  for (int kk = 0; kk < KR; ++kk) {
    for (int t = 0; t < T; ++t) acc[kk][t] = F::Load(dw + (k0 + kk) * ldw + t * 16);
  }
  for (int p = 0; p < pairs; ++p) {
    Bits z[T];
    for (int t = 0; t < T; ++t) z[t] = _mm512_loadu_si512(dz2 + p * ldz + t * 16);
    for (int kk = 0; kk < KR; ++kk) {
      const Bits hv = _mm512_set1_epi32(static_cast<int>(h2[p * ldh + k0 + kk]));
      for (int t = 0; t < T; ++t) acc[kk][t] = Dot(acc[kk][t], hv, z[t]);
    }
  }
  for (int kk = 0; kk < KR; ++kk) {
    for (int t = 0; t < T; ++t) F::Store(dw + (k0 + kk) * ldw + t * 16, acc[kk][t]);
  }
}

template <int T>
inline void WeightTiles16(const uint32_t* h2, int ldh, int k, const uint32_t* dz2, int ldz,
                          int pairs, float* dw, int ldw) {
  constexpr int KR = KRowsFor(T);
  for (int k0 = 0; k0 < k; k0 += KR) WeightTile16<T, KR>(h2, ldh, k0, dz2, ldz, pairs, dw, ldw);
}

// The rows of a block paired: out [kBlock / 2, n] lanes (x[2p][j], x[2p+1][j]) from
// bfloat16 h16 or float32 h32 [kBlock, n] (one of them null), rows from `rows` zero.
inline void PairBlockRows(const uint16_t* h16, const float* h32, int n, int rows,
                          uint32_t* out) {
  const __m512 zero = F::Zero();
  for (int p = 0; p < kBlock / 2; ++p) {
    const int r = 2 * p;
    for (int j = 0; j < n; j += 16) {
      __m512 a = zero, b = zero;
      if (r < rows) {
        a = h16 ? Widen(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(h16 + r * n + j)))
                : F::Load(h32 + r * n + j);
      }
      if (r + 1 < rows) {
        b = h16 ? Widen(_mm256_loadu_si256(
                      reinterpret_cast<const __m256i*>(h16 + (r + 1) * n + j)))
                : F::Load(h32 + (r + 1) * n + j);
      }
      _mm512_storeu_si512(out + p * n + j, PairRows(a, b));
    }
  }
}

// Rows [0, rows) of float32 src [., width] (row stride ld) as a bfloat16 block
// [kBlock, pad], zeros around (CopyIn's, narrowed on the way).
inline void NarrowIn(const float* src, int64_t ld, int width, int rows, uint16_t* dst, int pad) {
  for (int r = 0; r < kBlock; ++r) {
    for (int j = 0; j < pad; j += 16) {
      __m512 v = F::Zero();
      if (r < rows && j < width) {
        v = j + 16 <= width ? F::Load(src + r * ld + j) : F::LoadPart(src + r * ld + j, width - j);
      }
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + r * pad + j), Narrow(v));
    }
  }
}

// A block of float32 [kBlock, n] as bfloat16, in order.
inline void NarrowBlock(const float* x, int count, uint16_t* out) {
  for (int i = 0; i < count; i += 16) {
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + i), Narrow(F::Load(x + i)));
  }
}

// One block's bfloat16 scratch.
struct Scratch16 {
  std::vector<uint16_t> act;   // the activations, layer after layer
  std::vector<size_t> at;      // where layer i's [kBlock, pad_i] starts
  std::vector<uint16_t> dz16;  // [kBlock, widest]
  std::vector<uint32_t> h2, dz2;  // [kBlock / 2, widest] each
  explicit Scratch16(const Net& net) {
    size_t total = 0;
    for (int p : net.pad) {
      at.push_back(total);
      total += static_cast<size_t>(kBlock) * p;
    }
    act.assign(total, 0);
    dz16.assign(static_cast<size_t>(kBlock) * net.widest(), 0);
    h2.assign(static_cast<size_t>(kBlock / 2) * net.widest(), 0);
    dz2.assign(h2.size(), 0);
  }
  uint16_t* layer(int i) { return act.data() + at[i]; }
};

// The forward pass of one block, its inputs in s->layer(0): layers up to `upto` (the
// last into out32 [kBlock, pad_L] when upto is every layer).
inline void Forward16(const Net& net, const Packed& p, Scratch16* s, int upto, float* out32) {
  for (int i = 0; i < upto; ++i) {
    const bool last = i + 1 == net.layers();
    Gemm16(s->layer(i), net.pad[i], net.dims[i], p.w2[i].data(), net.pad[i + 1],
           net.b[i].data(), !last, last ? nullptr : s->layer(i + 1), last ? out32 : nullptr);
  }
}

// The backward pass of one block (Backward's, in bfloat16 products): dz [kBlock, pad_L]
// float32 the output's gradient; dh scratch; dx [kBlock, pad_0] the input's.
inline void Backward16(const Net& net, const Packed& p, Scratch16* s, int rows, float* dz,
                       float* dh, float* dx, float* const* dw, float* const* db) {
  for (int i = net.layers() - 1; i >= 0; --i) {
    const int pin = net.pad[i], pout = net.pad[i + 1];
    for (int v = 0; v < pout; v += 16) {  // db: the column sums over the real rows
      __m512 acc = F::Load(db[i] + v);
      for (int r = 0; r < rows; ++r) acc = F::Add(acc, F::Load(dz + r * pout + v));
      F::Store(db[i] + v, acc);
    }
    PairBlockRows(nullptr, dz, pout, rows, s->dz2.data());
    PairBlockRows(s->layer(i), nullptr, pin, rows, s->h2.data());
    const int vectors = pout / 16, pairs = (rows + 1) / 2;
    for (int v = 0; v < vectors; v += 4) {
      const int off = v * 16;
      const uint32_t* z = s->dz2.data() + off;
      float* w = dw[i] + off;
      switch (std::min(4, vectors - v)) {
        case 4: WeightTiles16<4>(s->h2.data(), pin, net.dims[i], z, pout, pairs, w, pout); break;
        case 3: WeightTiles16<3>(s->h2.data(), pin, net.dims[i], z, pout, pairs, w, pout); break;
        case 2: WeightTiles16<2>(s->h2.data(), pin, net.dims[i], z, pout, pairs, w, pout); break;
        default: WeightTiles16<1>(s->h2.data(), pin, net.dims[i], z, pout, pairs, w, pout); break;
      }
    }
    NarrowBlock(dz, kBlock * pout, s->dz16.data());
    float* out = i == 0 ? dx : dh;
    Gemm16(s->dz16.data(), pout, net.dims[i + 1], p.wt2[i].data(), pin, nullptr, false,
           nullptr, out);
    if (i > 0) {
      const uint16_t* h = s->layer(i);
      for (int j = 0; j < kBlock * pin; j += 16) {
        const __m512 hv = Widen(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(h + j)));
        F::Store(dh + j, F::Pass(hv, F::Load(dh + j)));
      }
      std::swap(dz, dh);
    }
  }
}

// The op's loops over blocks [begin, end) of N points: the forward pass into y [N, D_L],
// the backward into dx [N, D_0] and one chunk's dw, db (padded).
inline void ForwardBlocks(const Net& net, const Packed& p, const float* x, int64_t n,
                          int64_t begin, int64_t end, float* y) {
  Scratch16 s(net);
  std::vector<float> out(static_cast<size_t>(kBlock) * net.pad[net.layers()]);
  const int d0 = net.dims[0], dl = net.dims[net.layers()];
  for (int64_t blk = begin; blk < end; ++blk) {
    const int64_t r0 = blk * kBlock;
    const int rows = static_cast<int>(std::min<int64_t>(kBlock, n - r0));
    NarrowIn(x + r0 * d0, d0, d0, rows, s.layer(0), net.pad[0]);
    Forward16(net, p, &s, net.layers(), out.data());
    avx512::CopyOut(out.data(), net.pad[net.layers()], rows, y + r0 * dl, dl, dl);
  }
}

inline void BackwardBlocks(const Net& net, const Packed& p, const float* x, const float* dy,
                           int64_t n, int64_t begin, int64_t end, float* dx,
                           float* const* dw, float* const* db) {
  Scratch16 s(net);
  const int layers = net.layers(), d0 = net.dims[0], dl = net.dims[layers];
  std::vector<float> grads(3 * static_cast<size_t>(kBlock) * net.widest());
  float* dz = grads.data();
  float* dh = dz + kBlock * net.widest();
  float* dxb = dh + kBlock * net.widest();
  for (int64_t blk = begin; blk < end; ++blk) {
    const int64_t r0 = blk * kBlock;
    const int rows = static_cast<int>(std::min<int64_t>(kBlock, n - r0));
    NarrowIn(x + r0 * d0, d0, d0, rows, s.layer(0), net.pad[0]);
    Forward16(net, p, &s, layers - 1, nullptr);
    avx512::CopyIn(dy + r0 * dl, dl, dl, rows, dz, net.pad[layers]);
    Backward16(net, p, &s, rows, dz, dh, dxb, dw, db);
    avx512::CopyOut(dxb, net.pad[0], rows, dx + r0 * d0, d0, d0);
  }
}
