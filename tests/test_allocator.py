"""esnet.allocator: freed tensor memory is kept, so repeated large allocations stop faulting pages in."""

import subprocess
import sys

import pytest

from esnet.allocator import retain_freed_memory

# Faults of 20 allocate-and-free rounds of a 64 MiB tensor, counted in a fresh interpreter after 20 rounds of
# warm-up (the heap takes a few rounds to reach its steady size).
_PROBE = """
import resource, sys, torch
from esnet.allocator import retain_freed_memory
if sys.argv[1] in ("retain", "retain twice"):
    assert retain_freed_memory()
if sys.argv[1] == "retain twice":
    assert retain_freed_memory()  # a second call (another stage, a benchmark) must not undo the first
for _ in range(20):
    torch.ones(1 << 24)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    torch.ones(1 << 24)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_retained_memory_is_reused_without_page_faults():
    if not retain_freed_memory():
        pytest.skip("not glibc")
    pages = (1 << 26) // 4096  # one round's 64 MiB
    assert _faults("system") > 10 * pages  # glibc maps and unmaps a block this large every round
    assert _faults("retain") < pages // 4  # kept: not one round's worth


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_calling_it_again_keeps_the_memory_retained():
    if not retain_freed_memory():
        pytest.skip("not glibc")
    assert _faults("retain twice") < (1 << 26) // 4096 // 4
