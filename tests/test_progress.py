"""hypejax.progress: ticks from inside jit / scan / vmap reach the installed sinks."""
import jax
import jax.numpy as jnp
import numpy as np

from hypejax import progress


def _scan_with_ticks(x):
    def body(c, i):
        progress.tick("loop", i, 4, value=c)
        return c + 1.0, None

    return jax.lax.scan(body, x, jnp.arange(4))[0]


def test_ticks_inside_jit_and_vmap_reach_the_sink_and_change_nothing():
    seen = []
    f = jax.jit(jax.vmap(_scan_with_ticks))
    with progress.to(seen.append):
        out = f(jnp.asarray([0.0, 10.0]))
        jax.block_until_ready(out)
        jax.effects_barrier()
    np.testing.assert_array_equal(out, [4.0, 14.0])
    assert sorted((u.step, u.values["value"]) for u in seen) == sorted(
        [(s + 1, float(b + s)) for s in range(4) for b in (0.0, 10.0)])
    assert {u.label for u in seen} == {"loop"} and {u.total for u in seen} == {4}
    # The compiled program reports to whichever sink is current, none outside.
    again = []
    f(jnp.asarray([0.0, 1.0]))
    jax.effects_barrier()
    with progress.to(again.append):
        jax.block_until_ready(f(jnp.asarray([0.0, 1.0])))
        jax.effects_barrier()
    assert len(again) == 8 and len(seen) == 8


def test_throttle_says_the_first_update_of_a_label_then_at_most_every_few_seconds(monkeypatch):
    lines, now = [], [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    t = progress.Throttle(lines.append, every_s=5.0)
    for step in range(1, 11):
        t(progress.Update("es generation", step, 10, {"best_fitness": 0.123456}))
        now[0] += 1.0
    t(progress.Update("ppo update", 1, 3, {}))
    assert lines == ["es generation 1/10: best_fitness 0.1235", "es generation 6/10: best_fitness 0.1235",
                     "ppo update 1/3"]
