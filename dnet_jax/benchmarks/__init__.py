"""The measurements behind ``python -m dnet_jax.bench``, one module per section of its JSON:

``machine`` (the machine, ``matmul_peak``), ``depth_inference`` (latency and GFLOP/s per batch
size), ``layout`` (the shipped decoder against its literal form, with HLO censuses),
``dgc_latency`` (``dgc`` and ``dgc_robust`` on closed-form road scenes), ``predict_video``,
``train_step`` (samples/s and memory), ``input_pipeline`` (the loader alone and feeding the step),
``peer`` (the PyTorch peer in a subprocess, and the ratios), ``suite`` (the plan, the sections in
order, the summary beside the targets). ``timing`` (median of compiled calls) and
``xla_analysis`` (flops, memory, HLO op counts) serve them all.
"""
