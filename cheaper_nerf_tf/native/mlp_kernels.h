// The fused MLP's inner loops for one instruction set: included by mlp.cc once per
// instruction set, inside its own namespace and target region (no include guard, on
// purpose). It needs a struct S (the vector type and its operations, defined before
// the include) with:
//   V, kLanes (floats a vector), kAcc (accumulators that fit in the registers),
//   Load, Store, LoadPart / StorePart (the first n < kLanes floats; the rest read as 0),
//   Set1, Zero, Fma(a, b, c) = a b + c, Add, Relu, Pass(h, d) = h > 0 ? d : 0
// Every matrix here is row-major with rows padded to a multiple of 16 floats (kPad), so
// a row is whole vectors on every instruction set.

// R rows of C [., ldc] (T vectors wide, from column c0) = A [R, k] W [k, T] (+ bias),
// ReLU'd when relu. R T accumulators stay in registers for the whole k loop.
template <int T, int R>
__attribute__((noinline)) void Tile(const float* a, int lda, int k, const float* w, int ldw, const float* bias,
                 bool relu, float* c, int ldc) {
  typename S::V acc[R][T];
  for (int t = 0; t < T; ++t) {
    const typename S::V b = bias ? S::Load(bias + t * S::kLanes) : S::Zero();
    for (int r = 0; r < R; ++r) acc[r][t] = b;
  }
  for (int kk = 0; kk < k; ++kk) {
    typename S::V wv[T];
    for (int t = 0; t < T; ++t) wv[t] = S::Load(w + kk * ldw + t * S::kLanes);
    for (int r = 0; r < R; ++r) {
      const typename S::V av = S::Set1(a[r * lda + kk]);
      for (int t = 0; t < T; ++t) acc[r][t] = S::Fma(av, wv[t], acc[r][t]);
    }
  }
  for (int r = 0; r < R; ++r) {
    for (int t = 0; t < T; ++t) {
      S::Store(c + r * ldc + t * S::kLanes, relu ? S::Relu(acc[r][t]) : acc[r][t]);
    }
  }
}

// Rows a tile of T vectors takes: the most whose R T accumulators fit kAcc, among the
// divisors of kBlock (48), at most 12.
constexpr int RowsFor(int t) {
  return S::kAcc >= 12 * t ? 12 : S::kAcc >= 8 * t ? 8 : S::kAcc >= 6 * t ? 6
       : S::kAcc >= 4 * t ? 4 : S::kAcc >= 3 * t ? 3 : S::kAcc >= 2 * t ? 2 : 1;
}

// The k rows a weight-gradient tile takes: a power of 2 (at most 8, so that k rounded up
// to it stays inside the padded rows), its KR T accumulators within kAcc.
constexpr int KRowsFor(int t) {
  return S::kAcc >= 8 * t ? 8 : S::kAcc >= 4 * t ? 4 : S::kAcc >= 2 * t ? 2 : 1;
}

template <int T>
inline void Tiles(const float* a, int lda, int k, const float* w, int ldw, const float* bias,
                  bool relu, float* c, int ldc, int rows) {
  constexpr int R = RowsFor(T);
  for (int r = 0; r < rows; r += R) {
    Tile<T, R>(a + r * lda, lda, k, w, ldw, bias, relu, c + r * ldc, ldc);
  }
}

// C [rows, n] = A [rows, k] W [k, n] (+ bias [n]) (ReLU'd when relu); n a multiple of
// kPad, rows the block's (kBlock).
inline void Gemm(const float* a, int lda, int k, const float* w, int n, const float* bias,
                 bool relu, float* c, int rows) {
  const int vectors = n / S::kLanes;
  for (int v = 0; v < vectors; v += 4) {
    const int off = v * S::kLanes;
    const float* b = bias ? bias + off : nullptr;
    switch (std::min(4, vectors - v)) {
      case 4: Tiles<4>(a, lda, k, w + off, n, b, relu, c + off, n, rows); break;
      case 3: Tiles<3>(a, lda, k, w + off, n, b, relu, c + off, n, rows); break;
      case 2: Tiles<2>(a, lda, k, w + off, n, b, relu, c + off, n, rows); break;
      default: Tiles<1>(a, lda, k, w + off, n, b, relu, c + off, n, rows); break;
    }
  }
}

// dW [KR rows from k0, T vectors from the tile] += sum over rows of H [r, k] dZ [r, .]:
// the outer products of a block, KR T accumulators in registers over the rows.
template <int T, int KR>
__attribute__((noinline)) void WeightTile(const float* h, int ldh, int k0, const float* dz, int ldz, int rows,
                       float* dw, int ldw) {
  typename S::V acc[KR][T];
  for (int kk = 0; kk < KR; ++kk) {
    for (int t = 0; t < T; ++t) acc[kk][t] = S::Load(dw + (k0 + kk) * ldw + t * S::kLanes);
  }
  for (int r = 0; r < rows; ++r) {
    typename S::V z[T];
    for (int t = 0; t < T; ++t) z[t] = S::Load(dz + r * ldz + t * S::kLanes);
    for (int kk = 0; kk < KR; ++kk) {
      const typename S::V hv = S::Set1(h[r * ldh + k0 + kk]);
      for (int t = 0; t < T; ++t) acc[kk][t] = S::Fma(hv, z[t], acc[kk][t]);
    }
  }
  for (int kk = 0; kk < KR; ++kk) {
    for (int t = 0; t < T; ++t) S::Store(dw + (k0 + kk) * ldw + t * S::kLanes, acc[kk][t]);
  }
}

template <int T>
inline void WeightTiles(const float* h, int ldh, int k, const float* dz, int ldz, int rows,
                        float* dw, int ldw) {
  constexpr int KR = KRowsFor(T);
  for (int k0 = 0; k0 < k; k0 += KR) WeightTile<T, KR>(h, ldh, k0, dz, ldz, rows, dw, ldw);
}

// dW [k, n] += H [rows, k]^T dZ [rows, n] and db [n] += the column sums of dZ, over the
// block's real rows only (its padding rows never reach a gradient).
inline void WeightGrad(const float* h, int ldh, int k, const float* dz, int n, int rows,
                       float* dw, float* db) {
  const int vectors = n / S::kLanes;
  for (int v = 0; v < vectors; v += 4) {
    const int off = v * S::kLanes;
    switch (std::min(4, vectors - v)) {
      case 4: WeightTiles<4>(h, ldh, k, dz + off, n, rows, dw + off, n); break;
      case 3: WeightTiles<3>(h, ldh, k, dz + off, n, rows, dw + off, n); break;
      case 2: WeightTiles<2>(h, ldh, k, dz + off, n, rows, dw + off, n); break;
      default: WeightTiles<1>(h, ldh, k, dz + off, n, rows, dw + off, n); break;
    }
  }
  for (int v = 0; v < vectors; ++v) {
    typename S::V acc = S::Load(db + v * S::kLanes);
    for (int r = 0; r < rows; ++r) acc = S::Add(acc, S::Load(dz + r * n + v * S::kLanes));
    S::Store(db + v * S::kLanes, acc);
  }
}

// dZ = dH where H > 0 (the ReLU's gradient), over [rows, n] in place of dh.
inline void ReluGrad(const float* h, float* dh, int count) {
  for (int i = 0; i < count; i += S::kLanes) {
    S::Store(dh + i, S::Pass(S::Load(h + i), S::Load(dh + i)));
  }
}

// Rows [0, rows) of src [., width] (row stride ld) into dst [kBlock, pad], the padding
// columns and rows zero; or rows of a block back out (CopyOut). Vector copies: a libc
// memcpy call a row cost more than the row (rows are 12 to 256 bytes).
inline void CopyIn(const float* src, int64_t ld, int width, int rows, float* dst, int pad) {
  int r = 0;
  for (; r < rows; ++r) {
    const float* s = src + r * ld;
    float* d = dst + r * pad;
    int j = 0;
    for (; j + S::kLanes <= width; j += S::kLanes) S::Store(d + j, S::Load(s + j));
    if (j < width) {
      S::Store(d + j, S::LoadPart(s + j, width - j));  // zeros after the row's end
      j += S::kLanes;
    }
    for (; j < pad; j += S::kLanes) S::Store(d + j, S::Zero());
  }
  for (; r < kBlock; ++r) {
    for (int j = 0; j < pad; j += S::kLanes) S::Store(dst + r * pad + j, S::Zero());
  }
}

inline void CopyOut(const float* src, int pad, int rows, float* dst, int64_t ld, int width) {
  for (int r = 0; r < rows; ++r) {
    const float* s = src + r * pad;
    float* d = dst + r * ld;
    int j = 0;
    for (; j + S::kLanes <= width; j += S::kLanes) S::Store(d + j, S::Load(s + j));
    if (j < width) S::StorePart(d + j, S::Load(s + j), width - j);
  }
}

// The forward pass of one block: a [kBlock, lda] its inputs (act[0], or the op's input
// itself for a whole block); act[i + 1] = layer i of act[i], the last into act[layers],
// for layers 0 .. upto-1.
inline void Forward(const Net& net, const float* a, int lda, float* const* act, int upto) {
  for (int i = 0; i < upto; ++i) {
    Gemm(i ? act[i] : a, i ? net.pad[i] : lda, net.dims[i], net.w[i].data(), net.pad[i + 1],
         net.b[i].data(), i + 1 < net.layers(), act[i + 1], kBlock);
  }
}

// The backward pass of one block of `rows` real rows, its activations act[0 .. layers-1]
// in place and dz [kBlock, pad[layers]] holding the output's gradient (zero padding):
// adds the block's weight and bias gradients to dw, db; the input's gradient into dx
// [kBlock, pad[0]]. dh is scratch of kBlock x the widest pad.
inline void Backward(const Net& net, float* const* act, int rows, float* dz, float* dh,
                     float* dx, float* const* dw, float* const* db) {
  for (int i = net.layers() - 1; i >= 0; --i) {
    WeightGrad(act[i], net.pad[i], net.dims[i], dz, net.pad[i + 1], rows, dw[i], db[i]);
    float* out = i == 0 ? dx : dh;
    Gemm(dz, net.pad[i + 1], net.dims[i + 1], net.wt[i].data(), net.pad[i], nullptr, false, out,
         kBlock);
    if (i > 0) {
      ReluGrad(act[i], dh, kBlock * net.pad[i]);
      std::swap(dz, dh);  // both are kBlock x the widest pad
    }
  }
}
