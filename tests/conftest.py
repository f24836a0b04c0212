"""Suite-wide settings."""
import os

# torch.compile of the triangulation kernels (g2sr_core.lm_kernels) costs 20-60 s per variant on a
# 2-core box. The suite runs the kernels eagerly (the same code) and compiles them in one test,
# test_compiled_kernels_match_eager_and_fall_back_when_compiling_fails. Subprocesses inherit this.
os.environ.setdefault("G2SR_COMPILE_KERNELS", "0")
