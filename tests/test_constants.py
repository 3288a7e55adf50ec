"""``import jaxbroncho`` before JAX hoists closed-over arrays out of compiled programs
(jaxbroncho/__init__.py): the env's fixed data are passed as arguments, not
embedded as literals in every program."""

import jax
import jax.numpy as jnp


def test_a_closed_over_array_is_an_argument_not_a_literal():
    table = jnp.arange(250_000, dtype=jnp.float32)  # 1 MB: as text, about 2 MB
    text = jax.jit(lambda i: table[i] * 2.0).lower(3).as_text()
    assert len(text) < 50_000, "the closed-over array was embedded in the program"
    assert "tensor<250000xf32>" in text  # it is there, as an argument
