"""Capstan's domain code: force model, planning, anatomy, fitting and stores (no HTTP).

Importing the package points numba's on-disk kernel cache at a directory keyed by a hash of
these sources (:mod:`services.kernel_cache`): numba re-validates a cached kernel only against
the file that defines it, so a kernel that inlines a helper changed in another module would
otherwise keep loading stale machine code.
"""

from services.kernel_cache import configure_kernel_cache

configure_kernel_cache()
