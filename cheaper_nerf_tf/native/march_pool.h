// The marcher's pooling (marching.cc): a ray's kept samples, as the walk finds them, into
// groups of `factor` consecutive samples, as rendering/marching.py's pool() forms them.
// Included by marching.cc inside its anonymous namespace, after <algorithm>, <cstdint>,
// <memory> and <vector>.
#ifndef CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_
#define CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_

// A shard's pooled groups (the op's first seven outputs, in ray order) and how many kept
// samples they pool.
struct Buffer {
  std::vector<int32_t> ray, cand;
  std::vector<float> t0, t1, tp, p, order;
  int64_t samples = 0;

  void Reserve(int64_t groups) {
    for (auto* v : {&ray, &cand}) v->reserve(groups);
    for (auto* v : {&t0, &t1, &tp, &order}) v->reserve(groups);
    p.reserve(3 * groups);
  }
};

// A shard's kept samples, unpooled: ray begin + k's are samples [ends[k - 1], ends[k]).
// Its own array rather than a vector: a fully occupied grid keeps half a million samples
// a batch, and vector's push_back (not inlined, its regrowth copies) was a fifth of the
// walk; Reserve sizes it from the candidates' count once.
class Found {
 public:
  struct Sample {
    int32_t i;
    float t0, t1, tp, p[3];
  };

  void Reserve(int64_t n) {
    if (n > cap_) Grow(n);
  }
  void Add(const Sample& s) {
    if (size_ == cap_) Grow(std::max<int64_t>(2 * cap_, 1024));
    data_[size_++] = s;
  }
  int64_t size() const { return size_; }
  const Sample& operator[](int64_t k) const { return data_[k]; }

  std::vector<int64_t> ends;

 private:
  void Grow(int64_t n) {
    std::unique_ptr<Sample[]> bigger(new Sample[n]);  // uninitialised: only written first
    std::copy(data_.get(), data_.get() + size_, bigger.get());
    data_ = std::move(bigger);
    cap_ = n;
  }

  std::unique_ptr<Sample[]> data_;
  int64_t size_ = 0, cap_ = 0;
};

// One ray's kept samples, in order, into groups of `factor` consecutive samples of one
// run (a gap starts a new group): the first member's start, candidate and order, the
// largest end, and the members' point and parameter means (summed in order).
class Pooler {
 public:
  Pooler(Buffer* b, int64_t factor, int32_t ray, int32_t count)
      : b_(b), factor_(factor), ray_(ray), n_(static_cast<float>(std::max(count, 1))) {}

  void Add(int32_t i, float t0, float t1, float tp, const float* p) {
    // a new run or a full group starts a group (no division a sample)
    if (i != prev_ + 1 || members_ == factor_) {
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
  int64_t members_ = 0;
  float sum_tp_ = 0.0f, sum_p_[3] = {0.0f, 0.0f, 0.0f};
};

#endif  // CHEAPER_NERF_TF_NATIVE_MARCH_POOL_H_
