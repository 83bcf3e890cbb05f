"""Per-program XLA compiler options (passed as ``jax.jit(..., compiler_options=...)``).

Per compilation, so a caller's other programs keep their flags; backends other than the CPU ignore the
``xla_cpu_*`` options.
"""

# XLA:CPU hands convolutions and elementwise fusions to YNNPACK by default; for these models its
# convolutions are slower than XLA's own (docs/performance-history.md, "XLA options").
RUN_FAST = {"xla_cpu_experimental_ynn_fusion_type": ""}

# For programs where compile time matters more than run time: init runs once; `config.train.fast_compile`
# applies them to the train steps too (tests).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
