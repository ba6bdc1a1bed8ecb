"""The measurements behind ``python -m dnet_jax.bench``, one module per section of its JSON:

* ``machine``: the machine, ``matmul_peak`` (an f32 matmul rate measured in the run);
* ``depth_inference``: the depth network's latency and achieved GFLOP/s per batch size;
* ``layout``: the shipped decoder against its literal (naive) form, with HLO censuses;
* ``dgc_latency``: ``dgc.dgc_scale`` on closed-form road scenes (``dgc``, ``dgc_robust``);
* ``predict_video``: ``predict`` on a video (``predict_video``);
* ``train_step``: samples/s and memory of the jitted train step (``train_step``);
* ``input_pipeline``: the loader alone and feeding the train step (``input_pipeline``);
* ``peer``: the PyTorch peer in a subprocess and the ratios against it;
* ``suite``: the plan of a run, the sections in order, and the summary beside the targets.

``timing`` (median of compiled calls) and ``xla_analysis`` (flops, memory, HLO op counts) serve
them all.
"""
