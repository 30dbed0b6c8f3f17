"""The kernel profile's FLOP count (``benchmarks/profile_update.py``) on programs
whose products are known."""

import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

from profile_update import product_flops  # noqa: E402


def test_product_flops_counts_each_kernels_products():
    def program(x, w, a, b):
        y = jnp.tanh(x @ w)  # [128, 32] x [32, 48]
        batched = jnp.einsum("bij,bjk->bik", a, b)  # 7 x [5, 6] x [6, 9]
        return y.sum() + batched.sum()

    args = (jnp.ones((128, 32)), jnp.ones((32, 48)), jnp.ones((7, 5, 6)), jnp.ones((7, 6, 9)))
    flops = product_flops(jax.jit(program).lower(*args).compile().as_text())
    # Each product is counted for its own instruction and for the kernel (fusion) holding it.
    assert set(flops.values()) == {2 * 128 * 48 * 32, 2 * 7 * 5 * 9 * 6}, flops
