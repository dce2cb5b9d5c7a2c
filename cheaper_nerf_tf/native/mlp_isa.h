// The fused MLP's instruction sets: each one's vector operations (a struct S) with
// mlp_kernels.h's loops compiled for it in its own namespace and target region
// (portable, avx2, avx512, and bf16 for mlp_bf16.h), and the choice among them when an
// op is built (ChooseKernels: what the CPU reports, never what the build targeted).
// Included by mlp.cc inside its anonymous namespace, after Net and the block sizes.
#ifndef CHEAPER_NERF_TF_NATIVE_MLP_ISA_H_
#define CHEAPER_NERF_TF_NATIVE_MLP_ISA_H_

namespace portable {
typedef float V4 __attribute__((vector_size(16)));
struct S {
  using V = V4;
  static constexpr int kLanes = 4, kAcc = 8;
  static V Load(const float* p) { V v; std::memcpy(&v, p, sizeof v); return v; }
  static void Store(float* p, V v) { std::memcpy(p, &v, sizeof v); }
  static V LoadPart(const float* p, int n) {
    V v = Zero();
    for (int i = 0; i < n; ++i) v[i] = p[i];
    return v;
  }
  static void StorePart(float* p, V v, int n) {
    for (int i = 0; i < n; ++i) p[i] = v[i];
  }
  static V Set1(float x) { return V{x, x, x, x}; }
  static V Zero() { return V{0, 0, 0, 0}; }
  static V Fma(V a, V b, V c) { return a * b + c; }
  static V Add(V a, V b) { return a + b; }
  static V Relu(V a) { return a <= 0 ? Zero() : a; }  // NaN stays NaN, as tf.nn.relu
  static V Pass(V h, V d) { return h > 0 ? d : Zero(); }
};
#include "mlp_kernels.h"
}  // namespace portable

#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx2,fma"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#endif
namespace avx2 {
struct S {
  using V = __m256;
  static constexpr int kLanes = 8, kAcc = 11;
  static V Load(const float* p) { return _mm256_loadu_ps(p); }
  static void Store(float* p, V v) { _mm256_storeu_ps(p, v); }
  static __m256i Mask(int n) {  // lanes below n
    return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  }
  static V LoadPart(const float* p, int n) { return _mm256_maskload_ps(p, Mask(n)); }
  static void StorePart(float* p, V v, int n) { _mm256_maskstore_ps(p, Mask(n), v); }
  static V Set1(float x) { return _mm256_set1_ps(x); }
  static V Zero() { return _mm256_setzero_ps(); }
  static V Fma(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  static V Add(V a, V b) { return _mm256_add_ps(a, b); }
  static V Relu(V a) { return _mm256_max_ps(Zero(), a); }  // max(0, NaN) is NaN
  static V Pass(V h, V d) { return _mm256_and_ps(_mm256_cmp_ps(h, Zero(), _CMP_GT_OQ), d); }
};
#include "mlp_kernels.h"
}  // namespace avx2
#if defined(__clang__)
#pragma clang attribute pop
#pragma clang attribute push(__attribute__((target("avx512f,avx512vl,avx512dq,avx512bw,fma"))), apply_to = function)
#else
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512dq,avx512bw,fma")
#endif
namespace avx512 {
struct S {
  using V = __m512;
  static constexpr int kLanes = 16, kAcc = 24;
  static V Load(const float* p) { return _mm512_loadu_ps(p); }
  static void Store(float* p, V v) { _mm512_storeu_ps(p, v); }
  static V LoadPart(const float* p, int n) {
    return _mm512_maskz_loadu_ps(static_cast<__mmask16>((1u << n) - 1), p);
  }
  static void StorePart(float* p, V v, int n) {
    _mm512_mask_storeu_ps(p, static_cast<__mmask16>((1u << n) - 1), v);
  }
  static V Set1(float x) { return _mm512_set1_ps(x); }
  static V Zero() { return _mm512_setzero_ps(); }
  static V Fma(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  static V Add(V a, V b) { return _mm512_add_ps(a, b); }
  static V Relu(V a) { return _mm512_max_ps(Zero(), a); }
  static V Pass(V h, V d) {
    return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(h, Zero(), _CMP_GT_OQ), d);
  }
};
#include "mlp_kernels.h"
}  // namespace avx512
#if defined(__clang__)
#pragma clang attribute pop
#pragma clang attribute push(__attribute__((target("avx512f,avx512vl,avx512dq,avx512bw,avx512bf16,fma"))), apply_to = function)
#else
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512dq,avx512bw,avx512bf16,fma")
#endif
namespace bf16 {
using avx512::KRowsFor;
using avx512::RowsFor;
#include "mlp_bf16.h"
}  // namespace bf16
#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif
#endif

// One instruction set's two block functions.
struct Kernels {
  void (*forward)(const Net&, const float*, int, float* const*, int);
  void (*copy_in)(const float*, int64_t, int, int, float*, int);
  void (*copy_out)(const float*, int, int, float*, int64_t, int);
  void (*backward)(const Net&, float* const*, int, float*, float*, float*, float* const*,
                   float* const*);
  bool bf16 = false;  // the bf16 namespace's blocks instead (mlp_bf16.h)
};

// Whether the CPU runs the bfloat16 kernels (AVX512-BF16 beside AVX-512).
bool HasBf16() {
#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512bf16");
#else
  return false;
#endif
}

absl::Status ChooseFloatKernels(const std::string& isa, Kernels* k);

// The kernels for the isa and bf16 attributes: "auto" takes the widest the CPU has;
// bf16 needs AVX512-BF16 (isa auto or avx512).
absl::Status ChooseKernels(OpKernelConstruction* ctx, Kernels* k) {
  std::string isa;
  bool bf16 = false;
  TF_RETURN_IF_ERROR(ctx->GetAttr("isa", &isa));
  TF_RETURN_IF_ERROR(ctx->GetAttr("bf16", &bf16));
  TF_RETURN_IF_ERROR(ChooseFloatKernels(isa, k));
  if (!bf16) return absl::OkStatus();
  if (!HasBf16() || (isa != "auto" && isa != "avx512")) {
    return tensorflow::errors::InvalidArgument(
        "bf16 needs a CPU with AVX512-BF16 and isa auto or avx512 (this CPU ",
        HasBf16() ? "has" : "lacks", " it, isa = '", isa, "'); run float32 instead");
  }
  k->bf16 = true;
  return absl::OkStatus();
}

absl::Status ChooseFloatKernels(const std::string& isa, Kernels* k) {
  std::string want = isa;
#if defined(CHEAPER_NERF_X86) && defined(__GNUC__)
  const bool has512 = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
                      __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw");
  const bool has2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  if (want == "auto") want = has512 ? "avx512" : has2 ? "avx2" : "portable";
  if ((want == "avx512" && has512) || (want == "avx2" && has2)) {
    *k = want == "avx512" ? Kernels{avx512::Forward, avx512::CopyIn, avx512::CopyOut, avx512::Backward}
                          : Kernels{avx2::Forward, avx2::CopyIn, avx2::CopyOut, avx2::Backward};
    return absl::OkStatus();
  }
#else
  if (want == "auto") want = "portable";
#endif
  if (want == "portable") {
    *k = Kernels{portable::Forward, portable::CopyIn, portable::CopyOut, portable::Backward};
    return absl::OkStatus();
  }
  return tensorflow::errors::InvalidArgument(
      "isa = '", isa, "' is not one this CPU runs (auto, portable",
#if defined(CHEAPER_NERF_X86)
      ", avx2 or avx512 where the CPU has them",
#endif
      ")");
}

#endif  // CHEAPER_NERF_TF_NATIVE_MLP_ISA_H_
