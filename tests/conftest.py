"""Suite-wide settings."""
import os

# torch.compile of the triangulation kernels (g2sr_core.lm_kernels) costs 20-60 s per variant on a
# 2-core box. The suite runs the kernels eagerly (the same code) and compiles them in one test,
# test_compiled_kernels_match_eager_and_fall_back_when_compiling_fails. Subprocesses inherit this.
os.environ.setdefault("G2SR_COMPILE_KERNELS", "0")

# The compile cache the entry points use (g2sr_core.compiled.use_persistent_compile_cache), from the
# start: the tests that call an entry point's main() would otherwise move it mid-run, and the tests
# that compile after them would start from an empty cache.
from g2sr_core.compiled import use_persistent_compile_cache  # noqa: E402

use_persistent_compile_cache()
