// The hash encoding's inner loops, without TensorFlow (hash_encoding.cc's ops call them).
// A block of up to kBlock points is looked up at one level in two passes:
//
//   1. CornersOf: every point's 8 corner rows and trilinear weights, as arrays over the
//      block's points (structure of arrays), in one straight-line loop the compiler turns
//      into vector code (AVX2 under the build's x86-64-v3, NEON on aarch64). An AVX-512
//      build of the same loop measured no faster on an AVX-512 CPU, so nothing is chosen
//      at run time here;
//   2. Gather / Scatter: the rows read and summed into the features (forward), or the
//      features' gradient added into the rows (backward), point by point.
//
// Before the split, one point's corners were computed and read in one scalar loop
// (ScalarCorners, kept for levels too wide for 32-bit rows and as the reference): its
// index arithmetic, not the reads, bounded it. Both compute each weight and index with the
// same float32 operations as HashEncoding.call, and sum the corners in the same order, so
// the two give the same bits (tests/test_native.py).
#ifndef CHEAPER_NERF_TF_NATIVE_HASH_KERNELS_H_
#define CHEAPER_NERF_TF_NATIVE_HASH_KERNELS_H_

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace hash {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;
// points per block: a block's coordinates, corners (8 x kBlock rows and weights, 16 KiB)
// and features stay in L1/L2 while the levels pass over it
constexpr int kBlock = 256;

struct Level {
  float res;        // N_l
  int64_t offset;   // first row
  int64_t size;     // rows
  int64_t stride;   // N_l + 1 (dense levels)
  bool hashed;
};

// A coordinate clamped onto [0, 1]; NaN fails both tests and reads as 0.
inline float Clamp01(float p) { return p > 0.0f ? (p < 1.0f ? p : 1.0f) : 0.0f; }

// The 8 corners of point p's cell at one level: table rows and trilinear weights.
inline void ScalarCorners(const float* p, const Level& lv, int64_t rows[8], float w[8]) {
  float frac[3];
  uint32_t cell[3];
  for (int a = 0; a < 3; ++a) {
    const float pos = Clamp01(p[a]) * lv.res;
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

// A block's points at one level: row[c * kBlock + i] and w[c * kBlock + i] for corner c
// (ScalarCorners' order: c = 4 ox + 2 oy + oz) of point i < n. x, y, z are the points'
// clamped coordinates. Needs offset + size <= 2^31 (NarrowRows).
struct Corners {
  int32_t row[8 * kBlock];
  float w[8 * kBlock];
};

inline bool NarrowRows(const Level& lv) { return lv.offset + lv.size <= (int64_t{1} << 31); }

// ScalarCorners over a block: x, y, z [n] clamped coordinates, n <= kBlock. One loop of
// straight-line arithmetic (no call, no branch) that the compiler vectorises.
template <bool kHashed>
inline void CornersLoop(const float* __restrict x, const float* __restrict y,
                        const float* __restrict z, int n, const Level& lv,
                        int32_t* __restrict row, float* __restrict w) {
  const float res = lv.res, top = lv.res - 1.0f;
  const uint32_t base = static_cast<uint32_t>(lv.offset);
  const uint32_t mask = static_cast<uint32_t>(lv.size - 1);
  // a dense level's (N + 1)^3 corners fit its rows: every index here is below 2^31
  const uint32_t s1 = static_cast<uint32_t>(lv.stride), s2 = s1 * s1;
  for (int i = 0; i < n; ++i) {
    const float px = x[i] * res, py = y[i] * res, pz = z[i] * res;
    // floor(p) for 0 <= p <= 2^20 is its truncation, which vectorises (floorf does not
    // under -ftrapping-math); exact in int32 and back
    const float cx = std::min(static_cast<float>(static_cast<int32_t>(px)), top),
                cy = std::min(static_cast<float>(static_cast<int32_t>(py)), top),
                cz = std::min(static_cast<float>(static_cast<int32_t>(pz)), top);
    const float fx = px - cx, fy = py - cy, fz = pz - cz;
    const float gx = 1.0f - fx, gy = 1.0f - fy, gz = 1.0f - fz;
    const uint32_t ix = static_cast<uint32_t>(static_cast<int32_t>(cx));
    const uint32_t iy = static_cast<uint32_t>(static_cast<int32_t>(cy));
    const uint32_t iz = static_cast<uint32_t>(static_cast<int32_t>(cz));
    uint32_t r[8];
    if (kHashed) {
      const uint32_t y0 = iy * kPrime1, y1 = (iy + 1) * kPrime1;
      const uint32_t z0 = iz * kPrime2, z1 = (iz + 1) * kPrime2, x1 = ix + 1;
      r[0] = (ix ^ y0 ^ z0) & mask;
      r[1] = (ix ^ y0 ^ z1) & mask;
      r[2] = (ix ^ y1 ^ z0) & mask;
      r[3] = (ix ^ y1 ^ z1) & mask;
      r[4] = (x1 ^ y0 ^ z0) & mask;
      r[5] = (x1 ^ y0 ^ z1) & mask;
      r[6] = (x1 ^ y1 ^ z0) & mask;
      r[7] = (x1 ^ y1 ^ z1) & mask;
    } else {
      r[0] = ix + iy * s1 + iz * s2;
      r[1] = r[0] + s2;
      r[2] = r[0] + s1;
      r[3] = r[0] + s1 + s2;
      r[4] = r[0] + 1;
      r[5] = r[1] + 1;
      r[6] = r[2] + 1;
      r[7] = r[3] + 1;
    }
    for (int c = 0; c < 8; ++c) row[c * kBlock + i] = static_cast<int32_t>(base + r[c]);
    // ScalarCorners' products wx wy wz, in its order
    const float w00 = gx * gy, w01 = gx * fy, w10 = fx * gy, w11 = fx * fy;
    w[0 * kBlock + i] = w00 * gz;
    w[1 * kBlock + i] = w00 * fz;
    w[2 * kBlock + i] = w01 * gz;
    w[3 * kBlock + i] = w01 * fz;
    w[4 * kBlock + i] = w10 * gz;
    w[5 * kBlock + i] = w10 * fz;
    w[6 * kBlock + i] = w11 * gz;
    w[7 * kBlock + i] = w11 * fz;
  }
}

inline void CornersOf(const float* x, const float* y, const float* z, int n, const Level& lv,
                      Corners* out) {
  if (lv.hashed) {
    CornersLoop<true>(x, y, z, n, lv, out->row, out->w);
  } else {
    CornersLoop<false>(x, y, z, n, lv, out->row, out->w);
  }
}

// Points ahead whose rows the forward prefetches: in training the table comes from L3
// (Adam has just rewritten all of it), and a point's 8 rows are 8 cache misses the loop
// would wait for. 16-32 measured best (a lego_100 step's points, the table rewritten
// between calls: 1.2-1.3x over none; docs/roofline.md); 4 was slower than none. The backward
// needs none: each level's gradient rows are zeroed just before they are added into.
constexpr int kPrefetch = 16;

// The gather loops stay scalar: vectorised across points, GCC assembles each vector from
// single loads (vinsertps) and spills, slower than the loads alone.
#if defined(__clang__)
#define CHEAPER_NERF_SCALAR_LOOP _Pragma("clang loop vectorize(disable)")
#define CHEAPER_NERF_SCALAR_FN
#elif defined(__GNUC__)
#define CHEAPER_NERF_SCALAR_LOOP
#define CHEAPER_NERF_SCALAR_FN __attribute__((optimize("no-tree-vectorize")))
#else
#define CHEAPER_NERF_SCALAR_LOOP
#define CHEAPER_NERF_SCALAR_FN
#endif

template <int kF>
inline void PrefetchRows(const Corners& k, int i, const float* t) {
  for (int c = 0; c < 8; ++c) {
    __builtin_prefetch(t + static_cast<int64_t>(k.row[c * kBlock + i]) * kF);
  }
}

// out[i * width + k] = sum over corners c (in order) of w_c table[row_c, k], k < kF.
template <int kF>
CHEAPER_NERF_SCALAR_FN void Gather(const Corners& k, int n, const float* __restrict t,
                                   float* __restrict out, int64_t width) {
  CHEAPER_NERF_SCALAR_LOOP
  for (int i = 0; i < n; ++i) {
    if (i + kPrefetch < n) PrefetchRows<kF>(k, i + kPrefetch, t);
    float acc[kF] = {};
    for (int c = 0; c < 8; ++c) {
      const float wc = k.w[c * kBlock + i];
      const float* src = t + static_cast<int64_t>(k.row[c * kBlock + i]) * kF;
      for (int f = 0; f < kF; ++f) acc[f] += wc * src[f];
    }
    for (int f = 0; f < kF; ++f) out[i * width + f] = acc[f];
  }
}

// d[row_c, k] += w_c g[i * width + k] for every point i < n and corner c (in order).
template <int kF>
CHEAPER_NERF_SCALAR_FN void Scatter(const Corners& k, int n, const float* __restrict g,
                                    int64_t width, float* __restrict d) {
  CHEAPER_NERF_SCALAR_LOOP
  for (int i = 0; i < n; ++i) {
    float gi[kF];
    for (int f = 0; f < kF; ++f) gi[f] = g[i * width + f];
    for (int c = 0; c < 8; ++c) {
      const float wc = k.w[c * kBlock + i];
      float* dst = d + static_cast<int64_t>(k.row[c * kBlock + i]) * kF;
      for (int f = 0; f < kF; ++f) dst[f] += wc * gi[f];
    }
  }
}
#undef CHEAPER_NERF_SCALAR_LOOP
#undef CHEAPER_NERF_SCALAR_FN

}  // namespace hash

#endif  // CHEAPER_NERF_TF_NATIVE_HASH_KERNELS_H_
