// oneDNN 2-D convolutions (forward, data gradient, weight gradient) as XLA FFI handlers.
//
// Layouts: x (N, H, W, C) and y (N, Ho, Wo, O) row-major NHWC; w (KH, KW, C, O) row-major HWIO.
// All three buffers of a call share one element type, float32 or bfloat16 (bf16 accumulates in
// f32 inside oneDNN and rounds once on output).
//   y[n, i, j, o] = sum_{p, q, c} x[n, s_h*i + p - pt, s_w*j + q - pl, c] * w[p, q, c, o]
// with zero padding (pt, pb) rows and (pl, pr) columns. Ho = (H + pt + pb - KH) / s_h + 1.
// Each handler runs oneDNN on the calling thread's OpenMP team of `threads` threads; primitives
// are kept per thread, keyed by their shapes, and use a per-thread user scratchpad, so concurrent
// calls from XLA's worker threads share no state.
#include <cstdint>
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

// The weights in the primitive's own format: a reorder of the HWIO buffer, or the buffer itself.
memory weights_as(Context& ctx, const memory::desc& want, const Geometry& g, void* hwio) {
  memory user(memory::desc(g.wei, g.type, tag::hwio), ctx.engine, hwio);
  if (want == user.get_desc()) return user;
  memory out(want, ctx.engine);
  dnnl::reorder(user, out).execute(ctx.stream, user, out);
  return out;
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
  }
  return ffi::Error::Success();
}

// The cached backward primitive (data or weight gradient) of geometry g, created on first use.
template <typename Pd, typename Prim>
const Entry<Pd, Prim>& backward_entry(Context& ctx,
                                      std::unordered_map<std::string, Entry<Pd, Prim>>& cache,
                                      const Geometry& g) {
  auto it = cache.find(g.key);
  if (it == cache.end()) {
    auto hint = forward_pd(ctx, g, tag::any);
    Pd pd(ctx.engine, dnnl::algorithm::convolution_direct, memory::desc(g.src, g.type, tag::nhwc),
          memory::desc(g.wei, g.type, tag::any), memory::desc(g.dst, g.type, tag::nhwc),
          g.strides, g.pad_l, g.pad_r, hint, user_scratchpad());
    it = cache.emplace(g.key, Entry<Pd, Prim>{pd, Prim(pd)}).first;
  }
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
                                   int64_t threads) {
  return guarded([&] {
    omp_set_num_threads(static_cast<int>(threads));
    Context& ctx = context();
    Geometry g = geometry(x.dimensions(), dw->dimensions(), dy.dimensions(),
                          element_type(x, dy, dw->element_type()), sh, sw, pt, pb, pl, pr, threads);
    const auto& entry = backward_entry(ctx, ctx.backward_weights, g);
    const auto& pd = entry.pd;
    memory src(pd.src_desc(), ctx.engine, x.untyped_data());
    memory ddst(pd.diff_dst_desc(), ctx.engine, dy.untyped_data());
    memory user(memory::desc(g.wei, g.type, tag::hwio), ctx.engine, dw->untyped_data());
    bool direct = pd.diff_weights_desc() == user.get_desc();
    memory dwei = direct ? user : memory(pd.diff_weights_desc(), ctx.engine);
    memory pad(pd.scratchpad_desc(), ctx.engine, ctx.scratchpad(pd.scratchpad_desc().get_size()));
    entry.prim.execute(
        ctx.stream,
        {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_DIFF_WEIGHTS, dwei},
         {DNNL_ARG_SCRATCHPAD, pad}});
    if (!direct) dnnl::reorder(dwei, user).execute(ctx.stream, dwei, user);
    ctx.stream.wait();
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
                              DNET_CONV_BINDING());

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
