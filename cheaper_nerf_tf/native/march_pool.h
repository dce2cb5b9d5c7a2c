// The marcher's pooling (marching.cc): a ray's kept samples, as the walk finds them, into
// groups of `factor` consecutive samples, as rendering/marching.py's pool() forms them.
// Included by marching.cc inside its anonymous namespace, after <algorithm>, <cstdint>
// and <vector>.
#ifndef CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_
#define CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_

// A shard's pooled groups (the op's first seven outputs, in ray order) and how many kept
// samples they pool.
struct Buffer {
  std::vector<int32_t> ray, cand;
  std::vector<float> t0, t1, tp, p, order;
  int64_t samples = 0;
};

// A shard's kept samples, unpooled: ray begin + k's are samples[ends[k - 1], ends[k]).
struct Found {
  struct Sample {
    int32_t i;
    float t0, t1, tp, p[3];
  };
  std::vector<Sample> samples;
  std::vector<int64_t> ends;
};

// One ray's kept samples, in order, into groups of `factor` consecutive samples of one
// run (a gap starts a new group): the first member's start, candidate and order, the
// largest end, and the members' point and parameter means (summed in order).
class Pooler {
 public:
  Pooler(Buffer* b, int64_t factor, int32_t ray, int32_t count)
      : b_(b), factor_(factor), ray_(ray), n_(static_cast<float>(std::max(count, 1))) {}

  void Add(int32_t i, float t0, float t1, float tp, const float* p) {
    if (i != prev_ + 1) run_pos_ = 0;  // a new run starts a new group
    if (run_pos_ % factor_ == 0) {
      Close();
      b_->ray.push_back(ray_);
      b_->cand.push_back(i);
      b_->t0.push_back(t0);
      b_->order.push_back(static_cast<float>(i) / n_);
      b_->t1.push_back(t1);
      sum_tp_ = tp;
      for (int a = 0; a < 3; ++a) sum_p_[a] = p[a];
    } else {
      b_->t1.back() = std::max(b_->t1.back(), t1);
      sum_tp_ += tp;
      for (int a = 0; a < 3; ++a) sum_p_[a] += p[a];
    }
    ++members_;
    ++run_pos_;
    prev_ = i;
  }

  void Close() {
    if (members_ == 0) return;
    const float m = static_cast<float>(members_);
    b_->tp.push_back(sum_tp_ / m);
    for (int a = 0; a < 3; ++a) b_->p.push_back(sum_p_[a] / m);
    members_ = 0;
  }

 private:
  Buffer* b_;
  int64_t factor_;
  int32_t ray_;
  float n_;
  int32_t prev_ = -2;
  int64_t run_pos_ = 0, members_ = 0;
  float sum_tp_ = 0.0f, sum_p_[3] = {0.0f, 0.0f, 0.0f};
};

#endif  // CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_
