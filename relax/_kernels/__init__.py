"""Private kernels behind the public set functions of :mod:`relax`.

Segment reductions and sparse operators (``segments``), exclusive leave-one-out products
(``products``), per-call CSR row products (``row_products``), per-thread scratch buffers
and occurrence counts (``workspace``), the CSR layout of weighted coverage (``layout``),
the coverage greedy states (``coverage_state``) and the compiled lazy greedy
(``greedy_compiled``). Nothing here is part of the public API: names and signatures may change
with the functions that use them. Everything above ``relax`` reaches these kernels
through the set functions' methods and declared capability flags only.
"""
