"""Per-program XLA compiler options (passed as ``jax.jit(..., compiler_options=...)``).

Per compilation, so a caller's other programs keep their flags; backends other than the CPU ignore the
``xla_cpu_*`` options.
"""

# XLA:CPU hands convolutions and elementwise fusions to YNNPACK by default; for these models its
# convolutions are slower than XLA's own. Measured on 2 cores, float32, interleaved A/B:
# - inference (benchmarks/inference.py, batch 1): 721 px episode 0.07 -> 0.11 /s, cached query 0.27 -> 0.30 /s,
#   65 px episode 9.6 -> 12.0 /s;
# - training (batch 4): paper backbone step 1.57 -> 1.37 s, paper width 11.0 -> 8.2 s, quick backbone
#   25 -> 16.5 ms; the quick angle / width / quality steps within noise (45 / 40 / 53 ms either way).
RUN_FAST = {"xla_cpu_experimental_ynn_fusion_type": ""}

# For programs where compile time matters more than run time: init runs once (20 s -> 3 s for a small UNet
# on a busy CPU); `config.train.fast_compile` applies them to the train steps too (tests).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
