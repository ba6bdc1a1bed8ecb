// oneDNN 2-D convolutions (forward, data gradient, weight gradient) as XLA FFI handlers.
//
// Layouts: x (N, H, W, C) and y (N, Ho, Wo, O) row-major NHWC; w (KH, KW, C, O) row-major HWIO.
// All three buffers of a call share one element type, float32 or bfloat16 (bf16 accumulates in
// f32 inside oneDNN and rounds once on output).
//   y[n, i, j, o] = sum_{p, q, c} x[n, s_h*i + p - pt, s_w*j + q - pl, c] * w[p, q, c, o]
// with zero padding (pt, pb) rows and (pl, pr) columns. Ho = (H + pt + pb - KH) / s_h + 1.
// Each handler runs oneDNN on the calling thread's OpenMP team of `threads` threads; primitives
// are kept per thread, keyed by their shapes, and use a per-thread user scratchpad, so concurrent
// calls from XLA's worker threads share no state but the weight gradient's choice of algorithm.
//
// The weight gradient has three forms, whose speed depends on the CPU and the shape: oneDNN's
// kernel on the NHWC buffers themselves (`kNhwc`), on x and dy reordered to oneDNN's blocked
// layout (`kBlocked`), or with the HWIO gradient as its plain output (`kPlain`, a GEMM kernel
// where one exists). With `weight_grad` = kTuned, the first call of each shape times the forms
// oneDNN builds (reference kernels left out) on the call's own buffers and keeps the fastest for
// the process, so every later call of that shape, on any thread, sums in the same order.
#include <chrono>
#include <cstdint>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include <omp.h>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using tag = dnnl::memory::format_tag;
using dt = dnnl::memory::data_type;

namespace {

struct Geometry {
  memory::dims src, wei, dst, strides, pad_l, pad_r;
  dt type;
  std::string key;
};

struct BadType {
  ffi::DataType type;
};

struct BadForm {
  int64_t form;
};

dt element_type(const ffi::AnyBuffer& a, const ffi::AnyBuffer& b, ffi::DataType out) {
  ffi::DataType t = a.element_type();
  if (b.element_type() != t || out != t) throw BadType{t};
  if (t == ffi::DataType::F32) return dt::f32;
  if (t == ffi::DataType::BF16) return dt::bf16;
  throw BadType{t};
}

Geometry geometry(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> wd,
                  ffi::Span<const int64_t> yd, dt type, int64_t sh, int64_t sw, int64_t pt,
                  int64_t pb, int64_t pl, int64_t pr, int64_t threads) {
  Geometry g;
  g.type = type;
  g.src = {xd[0], xd[3], xd[1], xd[2]};
  g.wei = {wd[3], wd[2], wd[0], wd[1]};
  g.dst = {yd[0], yd[3], yd[1], yd[2]};
  g.strides = {sh, sw};
  g.pad_l = {pt, pl};
  g.pad_r = {pb, pr};
  g.key = std::to_string(static_cast<int>(type)) + ":";
  for (auto v : {xd[0], xd[1], xd[2], xd[3], wd[0], wd[1], wd[3], yd[1], yd[2], sh, sw, pt, pb,
                 pl, pr, threads})
    g.key += std::to_string(v) + ",";
  return g;
}

template <typename Pd, typename Prim>
struct Entry {
  Pd pd;
  Prim prim;
};

struct Context {
  dnnl::engine engine{dnnl::engine::kind::cpu, 0};
  dnnl::stream stream{engine};
  std::vector<char> scratch;
  std::unordered_map<std::string, Entry<dnnl::convolution_forward::primitive_desc,
                                        dnnl::convolution_forward>> forward;
  std::unordered_map<std::string, Entry<dnnl::convolution_backward_data::primitive_desc,
                                        dnnl::convolution_backward_data>> backward_data;
  std::unordered_map<std::string, Entry<dnnl::convolution_backward_weights::primitive_desc,
                                        dnnl::convolution_backward_weights>> backward_weights;
  std::unordered_map<std::string, int64_t> weight_grad_form;  // this thread's copy of the choice
  std::vector<char> reordered_x, reordered_dy, reordered_w, blocked_dw;  // reorders' outputs
  char* scratchpad(size_t n) {
    if (scratch.size() < n) scratch.resize(n);
    return scratch.data();
  }
};

Context& context() {
  thread_local Context ctx;
  return ctx;
}

dnnl::primitive_attr user_scratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

dnnl::convolution_forward::primitive_desc forward_pd(Context& ctx, const Geometry& g,
                                                     tag weights_tag) {
  return dnnl::convolution_forward::primitive_desc(
      ctx.engine, dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct,
      memory::desc(g.src, g.type, tag::nhwc), memory::desc(g.wei, g.type, weights_tag),
      memory::desc(g.dst, g.type, tag::nhwc), g.strides, g.pad_l, g.pad_r, user_scratchpad());
}

// `user` as the layout `want`: the buffer itself, or a reorder of it into `store`, a buffer of
// this thread's that grows to the largest size asked (a fresh one per call would be paged in by
// the kernel each time: ~8 ms for a 512→512 3×3 kernel's 9.4 MB).
memory as_layout(Context& ctx, memory user, const memory::desc& want, std::vector<char>& store) {
  if (want == user.get_desc()) return user;
  if (store.size() < want.get_size()) store.resize(want.get_size());
  memory out(want, ctx.engine, store.data());
  dnnl::reorder(user, out).execute(ctx.stream, user, out);
  return out;
}

// The weights in the primitive's own format: a reorder of the HWIO buffer, or the buffer itself.
memory weights_as(Context& ctx, const memory::desc& want, const Geometry& g, void* hwio) {
  memory user(memory::desc(g.wei, g.type, tag::hwio), ctx.engine, hwio);
  return as_layout(ctx, user, want, ctx.reordered_w);
}

template <typename F>
ffi::Error guarded(F&& f) {
  try {
    f();
  } catch (const dnnl::error& e) {
    return ffi::Error(ffi::ErrorCode::kInternal, std::string("oneDNN convolution: ") + e.what());
  } catch (const BadType& e) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "oneDNN convolution: buffers must all be float32 or all bfloat16, got type " +
                          std::to_string(static_cast<int>(e.type)));
  } catch (const BadForm& e) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "oneDNN convolution: weight_grad must be 0 (tuned), 1 (nhwc), 2 (blocked) "
                      "or 3 (plain), got " + std::to_string(e.form));
  }
  return ffi::Error::Success();
}

// The cached backward primitive (data or weight gradient) of geometry g, created on first use,
// with activations in `act` and weights in `wei` (tag::any: the primitive's choice).
template <typename Pd, typename Prim>
const Entry<Pd, Prim>& backward_entry(Context& ctx,
                                      std::unordered_map<std::string, Entry<Pd, Prim>>& cache,
                                      const Geometry& g, tag act = tag::nhwc,
                                      tag wei = tag::any, const std::string& suffix = "") {
  auto it = cache.find(g.key + suffix);
  if (it == cache.end()) {
    auto hint = forward_pd(ctx, g, tag::any);
    Pd pd(ctx.engine, dnnl::algorithm::convolution_direct, memory::desc(g.src, g.type, act),
          memory::desc(g.wei, g.type, wei), memory::desc(g.dst, g.type, act), g.strides,
          g.pad_l, g.pad_r, hint, user_scratchpad());
    it = cache.emplace(g.key + suffix, Entry<Pd, Prim>{pd, Prim(pd)}).first;
  }
  return it->second;
}

enum WeightGradForm : int64_t { kTuned = 0, kNhwc = 1, kBlocked = 2, kPlain = 3 };
using WeightGradEntry = Entry<dnnl::convolution_backward_weights::primitive_desc,
                              dnnl::convolution_backward_weights>;

const WeightGradEntry& weight_grad_entry(Context& ctx, const Geometry& g, int64_t form) {
  tag act = form == kBlocked ? tag::any : tag::nhwc;
  tag wei = form == kPlain ? tag::hwio : tag::any;
  return backward_entry(ctx, ctx.backward_weights, g, act, wei, "/" + std::to_string(form));
}

// dw (HWIO) = the weight gradient of x (NHWC) and dy (NHWC) by the primitive of `entry`.
void run_weight_grad(Context& ctx, const WeightGradEntry& entry, const Geometry& g, void* x,
                     void* dy, void* dw) {
  const auto& pd = entry.pd;
  memory src = as_layout(ctx, memory(memory::desc(g.src, g.type, tag::nhwc), ctx.engine, x),
                         pd.src_desc(), ctx.reordered_x);
  memory ddst = as_layout(ctx, memory(memory::desc(g.dst, g.type, tag::nhwc), ctx.engine, dy),
                          pd.diff_dst_desc(), ctx.reordered_dy);
  memory user(memory::desc(g.wei, g.type, tag::hwio), ctx.engine, dw);
  bool direct = pd.diff_weights_desc() == user.get_desc();
  auto& store = ctx.blocked_dw;
  if (!direct && store.size() < pd.diff_weights_desc().get_size())
    store.resize(pd.diff_weights_desc().get_size());
  memory dwei = direct ? user : memory(pd.diff_weights_desc(), ctx.engine, store.data());
  memory pad(pd.scratchpad_desc(), ctx.engine, ctx.scratchpad(pd.scratchpad_desc().get_size()));
  entry.prim.execute(ctx.stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, ddst},
                                  {DNNL_ARG_DIFF_WEIGHTS, dwei}, {DNNL_ARG_SCRATCHPAD, pad}});
  if (!direct) dnnl::reorder(dwei, user).execute(ctx.stream, dwei, user);
  ctx.stream.wait();
}

std::mutex tuned_mutex;
std::unordered_map<std::string, int64_t> tuned_forms;  // geometry key -> the fastest form

// The form for geometry g: the process's choice, timed once by the first thread that meets g
// (the forms in turn, three rounds, the best of each form's runs); the others wait for it and
// take the same.
int64_t tuned_form(Context& ctx, const Geometry& g, void* x, void* dy, void* dw) {
  auto mine = ctx.weight_grad_form.find(g.key);
  if (mine != ctx.weight_grad_form.end()) return mine->second;
  std::lock_guard<std::mutex> lock(tuned_mutex);
  auto it = tuned_forms.find(g.key);
  if (it == tuned_forms.end()) {
    std::vector<std::pair<int64_t, const WeightGradEntry*>> forms;
    for (int64_t form : {kNhwc, kBlocked, kPlain}) {
      try {
        const auto& entry = weight_grad_entry(ctx, g, form);
        if (std::string(entry.pd.impl_info_str()).rfind("ref", 0) != 0)
          forms.emplace_back(form, &entry);
      } catch (const dnnl::error&) {
      }
    }
    std::vector<double> best_s(forms.size(), 1e300);
    for (int round = 0; round < 3 && forms.size() > 1; ++round) {
      for (size_t i = 0; i < forms.size(); ++i) {
        auto t0 = std::chrono::steady_clock::now();
        run_weight_grad(ctx, *forms[i].second, g, x, dy, dw);
        double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        if (s < best_s[i]) best_s[i] = s;
      }
    }
    int64_t best = kNhwc;
    for (size_t i = 0, b = 0; i < forms.size(); ++i)
      if (best_s[i] <= best_s[b]) b = i, best = forms[i].first;
    it = tuned_forms.emplace(g.key, best).first;
  }
  ctx.weight_grad_form.emplace(g.key, it->second);
  return it->second;
}

ffi::Error ConvForwardImpl(ffi::AnyBuffer x, ffi::AnyBuffer w,
                           ffi::Result<ffi::AnyBuffer> y, int64_t sh, int64_t sw, int64_t pt,
                           int64_t pb, int64_t pl, int64_t pr, int64_t threads) {
  return guarded([&] {
    omp_set_num_threads(static_cast<int>(threads));
    Context& ctx = context();
    Geometry g = geometry(x.dimensions(), w.dimensions(), y->dimensions(),
                          element_type(x, w, y->element_type()), sh, sw, pt, pb, pl, pr, threads);
    auto it = ctx.forward.find(g.key);
    if (it == ctx.forward.end()) {
      auto pd = forward_pd(ctx, g, tag::any);
      it = ctx.forward.emplace(g.key, decltype(it->second){pd, dnnl::convolution_forward(pd)}).first;
    }
    const auto& pd = it->second.pd;
    memory wm = weights_as(ctx, pd.weights_desc(), g, w.untyped_data());
    memory src(pd.src_desc(), ctx.engine, x.untyped_data());
    memory dst(pd.dst_desc(), ctx.engine, y->untyped_data());
    memory pad(pd.scratchpad_desc(), ctx.engine, ctx.scratchpad(pd.scratchpad_desc().get_size()));
    it->second.prim.execute(
        ctx.stream,
        {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wm}, {DNNL_ARG_DST, dst},
         {DNNL_ARG_SCRATCHPAD, pad}});
    ctx.stream.wait();
  });
}

ffi::Error ConvBackwardDataImpl(ffi::AnyBuffer dy, ffi::AnyBuffer w,
                                ffi::Result<ffi::AnyBuffer> dx, int64_t sh, int64_t sw,
                                int64_t pt, int64_t pb, int64_t pl, int64_t pr, int64_t threads) {
  return guarded([&] {
    omp_set_num_threads(static_cast<int>(threads));
    Context& ctx = context();
    Geometry g = geometry(dx->dimensions(), w.dimensions(), dy.dimensions(),
                          element_type(dy, w, dx->element_type()), sh, sw, pt, pb, pl, pr, threads);
    const auto& entry = backward_entry(ctx, ctx.backward_data, g);
    const auto& pd = entry.pd;
    memory wm = weights_as(ctx, pd.weights_desc(), g, w.untyped_data());
    memory ddst(pd.diff_dst_desc(), ctx.engine, dy.untyped_data());
    memory dsrc(pd.diff_src_desc(), ctx.engine, dx->untyped_data());
    memory pad(pd.scratchpad_desc(), ctx.engine, ctx.scratchpad(pd.scratchpad_desc().get_size()));
    entry.prim.execute(
        ctx.stream,
        {{DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_WEIGHTS, wm}, {DNNL_ARG_DIFF_SRC, dsrc},
         {DNNL_ARG_SCRATCHPAD, pad}});
    ctx.stream.wait();
  });
}

ffi::Error ConvBackwardWeightsImpl(ffi::AnyBuffer x, ffi::AnyBuffer dy,
                                   ffi::Result<ffi::AnyBuffer> dw, int64_t sh, int64_t sw,
                                   int64_t pt, int64_t pb, int64_t pl, int64_t pr,
                                   int64_t threads, int64_t weight_grad) {
  return guarded([&] {
    if (weight_grad < kTuned || weight_grad > kPlain) throw BadForm{weight_grad};
    omp_set_num_threads(static_cast<int>(threads));
    Context& ctx = context();
    Geometry g = geometry(x.dimensions(), dw->dimensions(), dy.dimensions(),
                          element_type(x, dy, dw->element_type()), sh, sw, pt, pb, pl, pr, threads);
    void *xp = x.untyped_data(), *dyp = dy.untyped_data(), *dwp = dw->untyped_data();
    int64_t form = weight_grad == kTuned ? tuned_form(ctx, g, xp, dyp, dwp) : weight_grad;
    run_weight_grad(ctx, weight_grad_entry(ctx, g, form), g, xp, dyp, dwp);
  });
}

}  // namespace

#define DNET_CONV_BINDING()       \
  ffi::Ffi::Bind()                             \
      .Arg<ffi::AnyBuffer>()                   \
      .Arg<ffi::AnyBuffer>()                   \
      .Ret<ffi::AnyBuffer>()                   \
      .Attr<int64_t>("sh")                     \
      .Attr<int64_t>("sw")                     \
      .Attr<int64_t>("pt")                     \
      .Attr<int64_t>("pb")                     \
      .Attr<int64_t>("pl")                     \
      .Attr<int64_t>("pr")                     \
      .Attr<int64_t>("threads")

XLA_FFI_DEFINE_HANDLER_SYMBOL(DnetConvForward, ConvForwardImpl, DNET_CONV_BINDING());
XLA_FFI_DEFINE_HANDLER_SYMBOL(DnetConvBackwardData, ConvBackwardDataImpl,
                              DNET_CONV_BINDING());
XLA_FFI_DEFINE_HANDLER_SYMBOL(DnetConvBackwardWeights, ConvBackwardWeightsImpl,
                              DNET_CONV_BINDING().Attr<int64_t>("weight_grad"));

namespace {
const int64_t kProbeX[4] = {1, 8, 8, 16};  // NHWC
const int64_t kProbeW[4] = {3, 3, 16, 16};  // HWIO
}  // namespace

// 1 when this CPU's oneDNN creates a bfloat16 convolution (a native or emulated kernel), else 0.
extern "C" int DnetBf16Supported() {
  try {
    ffi::Span<const int64_t> x(kProbeX, 4), w(kProbeW, 4);
    Geometry g = geometry(x, w, x, dt::bf16, 1, 1, 1, 1, 1, 1, 1);
    forward_pd(context(), g, tag::any);
  } catch (const dnnl::error&) {
    return 0;
  }
  return 1;
}
