// The marcher's walk of one ray (marching.cc): its cells crossed, and its candidates
// next to occupied cells tried as the TF path computes them. Included by marching.cc
// inside its anonymous namespace, after <algorithm>, <cmath>, <cstdint> and tf_op.h.
#ifndef CHEAPER_NERF_TF_NATIVE_MARCH_WALK_H_
#define CHEAPER_NERF_TF_NATIVE_MARCH_WALK_H_

inline uint64_t SplitMix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// A uniform float in [0, 1) from (seed, ray, candidate): 24 random bits.
inline float Uniform(uint64_t key, int64_t ray, int64_t i) {
  const uint64_t h = SplitMix(key ^ SplitMix((static_cast<uint64_t>(ray) << 32) ^
                                             static_cast<uint64_t>(i)));
  return static_cast<float>(h >> 40) * (1.0f / 16777216.0f);
}

// The op's inputs (read only) and the walk over them, ray by ray.
struct Walk {
  const float *o, *d, *near, *far, *dt;
  const int32_t* count;
  const bool* occ;
  const float *lo, *hi, *cell;
  int res;
  bool jitter;
  uint64_t key;

  // TryRange(r, i0, i1, fn): candidates i0 .. i1 of ray r, computed as the TF path
  // computes them; fn(i, t0, t1, tp, p) for each one kept, in order. A chunk of
  // candidates at a time, in straight-line loops that GCC vectorises (the three
  // divisions a candidate were most of a fully occupied grid's walk), then the kept
  // ones handed on one by one.
  template <typename Fn>
  void TryRange(int64_t r, int32_t i0, int32_t i1, Fn&& fn) const {
    constexpr int kChunk = 64;
    float t0[kChunk], t1[kChunk], tp[kChunk], u[kChunk], p[3][kChunk];
    int32_t ijk[3][kChunk], keep[kChunk];  // int32, not bool: GCC vectorises int masks
    const float near_r = near[r], far_r = far[r], dt_r = dt[r];
    const float top = static_cast<float>(res - 1);
    // one axis of a chunk's points: p = o + d tp, inside the box, and its cell
    auto axis = [&](int ax, int m) {
      const float oa = o[3 * r + ax], da = d[3 * r + ax], lo_a = lo[ax], hi_a = hi[ax];
      const float cell_a = cell[ax];
      float* pa = p[ax];
      int32_t* ca = ijk[ax];
      for (int j = 0; j < m; ++j) {
        const float x = oa + da * tp[j];
        pa[j] = x;
        keep[j] &= static_cast<int32_t>(x >= lo_a) & static_cast<int32_t>(x <= hi_a);
        // floor((x - lo) / cell) clamped onto [0, res - 1]: clamped first as a float,
        // a truncation gives the same cell (NaN reads as 0: outside, never kept)
        const float v = (x - lo_a) / cell_a;
        const float c = v > 0.0f ? v : 0.0f;
        ca[j] = static_cast<int32_t>(c < top ? c : top);
      }
    };
    for (int32_t first = i0; first <= i1; first += kChunk) {
      const int m = static_cast<int>(std::min<int64_t>(kChunk, int64_t{i1} - first + 1));
      for (int j = 0; j < m; ++j) u[j] = jitter ? Uniform(key, r, first + j) : 0.5f;
      for (int j = 0; j < m; ++j) {
        const float a = near_r + static_cast<float>(first + j) * dt_r;
        const float b = a + dt_r;
        t0[j] = a;
        t1[j] = far_r < b ? far_r : b;  // std::min(t0 + dt, far)
        tp[j] = a + (t1[j] - a) * u[j];
        keep[j] = static_cast<int32_t>(t1[j] > a);
      }
      axis(0, m);
      axis(1, m);
      axis(2, m);
      for (int j = 0; j < m; ++j) {
        if (!keep[j]) continue;
        const int64_t cell_j = (static_cast<int64_t>(ijk[0][j]) * res + ijk[1][j]) * res +
                               ijk[2][j];
        if (!occ[cell_j]) continue;
        const float pj[3] = {p[0][j], p[1][j], p[2][j]};
        fn(first + j, t0[j], t1[j], tp[j], pj);
      }
    }
  }

  // Visit(r, fn): fn(...) for every kept candidate of ray r, in order. The ray's cells
  // are walked first (Amanatides & Woo, in double); only the candidates within a step
  // of a run of occupied cells are tried, each exactly as above, so the kept set is the
  // TF path's (a candidate left out lies a whole step inside empty cells, far beyond
  // round-off), at the cost of the cells crossed instead of every candidate.
  template <typename Fn>
  void Visit(int64_t r, Fn&& fn) const {
    const int32_t n = count[r];
    if (n <= 0) return;
    const float* orr = o + 3 * r;
    const float* drr = d + 3 * r;
    if (!(Finite(orr[0]) && Finite(orr[1]) && Finite(orr[2]) && Finite(drr[0]) &&
          Finite(drr[1]) && Finite(drr[2]) && Finite(near[r]) && Finite(far[r]) &&
          Finite(dt[r]) && dt[r] > 0.0f))
      return;  // no samples, as the TF path keeps none (march())
    const double step = dt[r], t_first = near[r];
    const double t_end = std::min<double>(far[r], t_first + n * step);
    Cells cells;
    if (!Enter(r, t_first, &cells)) {  // rays not clipped to the box: every candidate
      TryRange(r, 0, n - 1, fn);
      return;
    }
    int32_t next = 0;  // the first candidate not yet tried
    WalkCells(cells, t_first, t_end, [&](double ta, double tb) {
      // clamped as doubles to [next, n - 1] before the cast: always representable
      const int32_t i0 = static_cast<int32_t>(std::min<double>(
          n, std::max<double>(next, std::floor((ta - t_first) / step) - 1.0)));
      const int32_t i1 = static_cast<int32_t>(std::max<double>(
          -1.0, std::min<double>(n - 1, std::ceil((tb - t_first) / step) + 1.0)));
      TryRange(r, i0, i1, fn);
      next = std::max(next, i1 + 1);
    });
  }

  // Where a ray's walk starts (Amanatides & Woo): its cell, each axis's direction, the
  // parameter of the next face on each axis and the parameter across one cell.
  struct Cells {
    int ijk[3], dir[3];
    double t_max[3], t_delta[3];
  };

  // Ray r's Cells at parameter t_first; false where the point lies outside the box (by
  // more than a thousandth of a cell).
  bool Enter(int64_t r, double t_first, Cells* c) const {
    const float* orr = o + 3 * r;
    const float* drr = d + 3 * r;
    bool outside = false;
    for (int a = 0; a < 3; ++a) {
      const double x = orr[a] + static_cast<double>(drr[a]) * t_first;
      outside |= x < lo[a] - 1e-3 * cell[a] || x > hi[a] + 1e-3 * cell[a];
      const double at = std::floor((x - lo[a]) / cell[a]);
      c->ijk[a] = static_cast<int>(std::min(std::max(at, 0.0), static_cast<double>(res - 1)));
      c->dir[a] = drr[a] > 0.0f ? 1 : (drr[a] < 0.0f ? -1 : 0);
      if (c->dir[a] == 0) {
        c->t_max[a] = c->t_delta[a] = HUGE_VAL;
      } else {
        const double face =
            lo[a] + (c->ijk[a] + (c->dir[a] > 0 ? 1 : 0)) * static_cast<double>(cell[a]);
        c->t_max[a] = (face - orr[a]) / drr[a];
        c->t_delta[a] = cell[a] / std::fabs(static_cast<double>(drr[a]));
      }
    }
    return !outside;
  }

  // The cells from `cells` on, until t_end or the box's side: span(ta, tb) for each run
  // of occupied cells the ray crosses in [ta, tb].
  template <typename Span>
  void WalkCells(const Cells& cells, double t_first, double t_end, Span&& span) const {
    // the walk in scalars: with the cell and its faces in arrays indexed by the axis,
    // each step waited on the stores of the step before (40% of a trained grid's march)
    double tx = cells.t_max[0], ty = cells.t_max[1], tz = cells.t_max[2];
    int x = cells.ijk[0], y = cells.ijk[1], z = cells.ijk[2];
    const int* dir = cells.dir;
    int64_t c = (static_cast<int64_t>(x) * res + y) * res + z;
    const int64_t step_x = int64_t{dir[0]} * res * res, step_y = int64_t{dir[1]} * res;
    const int64_t step_z = dir[2];
    double t_in = t_first, span_start = 0.0;
    bool in_span = false;
    while (t_in < t_end) {
      const bool filled = occ[c];
      if (filled != in_span) {
        if (filled) {
          span_start = t_in;
        } else {
          span(span_start, t_in);
        }
        in_span = filled;
      }
      // the nearest face's axis, ties as t_max[0] < t_max[1] ? (.. < t_max[2] ? 0 : 2)
      // : (t_max[1] < t_max[2] ? 1 : 2) break them; leaving the box ends the walk
      if (tx < ty && tx < tz) {
        x += dir[0];
        c += step_x;
        t_in = tx;
        tx += cells.t_delta[0];
        if (x < 0 || x >= res) break;
      } else if (!(tx < ty) && ty < tz) {
        y += dir[1];
        c += step_y;
        t_in = ty;
        ty += cells.t_delta[1];
        if (y < 0 || y >= res) break;
      } else {
        z += dir[2];
        c += step_z;
        t_in = tz;
        tz += cells.t_delta[2];
        if (z < 0 || z >= res) break;
      }
    }
    if (in_span) span(span_start, t_end);
  }
};

#endif  // CHEAPER_NERF_TF_NATIVE_MARCH_WALK_H_
