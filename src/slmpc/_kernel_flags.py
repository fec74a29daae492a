"""Compile flags shared by slmpc's Numba kernels.

The GA's kernels (:mod:`slmpc.solvers._ga_kernels`) do not use them: their results are
bit-identical for any number of threads, which reassociation would break.
"""

#: Numba ``fastmath`` flags: reassociation and contraction only. With them LLVM
#: vectorizes the kernels' dot-product loops (a Cholesky's inner products, a small
#: matrix product) and fuses multiply-adds: the same numbers to rounding, 30-40 % less
#: time on the 14-state chain's condensing and QP. NaN and infinity keep their IEEE
#: meaning (no ``nnan``/``ninf``), so every finiteness check and every NaN that marks a
#: failure still works.
FASTMATH = {"reassoc", "contract"}
