"""diffdef_jax.compat: the JAX 0.11 aliases are added where missing, idempotent, else a no-op."""

from types import ModuleType

import jax

from diffdef_jax import compat


def _fake(**attrs) -> ModuleType:
    m = ModuleType("fake_hijax")
    for k, v in attrs.items():
        setattr(m, k, v)
    return m


def test_alias_added_where_missing_and_idempotent():
    class Primitive:  # JAX 0.11 layout: only the new name
        pass

    fake = _fake(Primitive=Primitive)
    mods = {"jax.experimental.hijax": fake}
    assert compat.apply(mods) == ["jax.experimental.hijax.HiPrimitive = "
                                  "jax.experimental.hijax.Primitive"]
    assert fake.HiPrimitive is Primitive
    assert compat.apply(mods) == []  # second call: nothing to do
    assert fake.HiPrimitive is Primitive


def test_existing_name_never_overwritten():
    class Old:
        pass

    class New:
        pass

    fake = _fake(HiPrimitive=Old, Primitive=New)
    assert compat.apply({"jax.experimental.hijax": fake}) == []
    assert fake.HiPrimitive is Old


def test_neither_name_or_no_module_is_a_no_op():
    fake = _fake()
    assert compat.apply({"jax.experimental.hijax": fake}) == []
    assert not hasattr(fake, "HiPrimitive")
    assert compat.apply({}) == []


def test_installed_jax_has_what_flax_needs():
    import jax.experimental.hijax as hjx

    assert hasattr(hjx, "HiPrimitive")  # flax/nnx/variablelib.py subclasses it
    if jax.__version__.startswith("0.10."):  # the pinned JAX: the patch changed nothing
        assert compat.APPLIED == []
    assert compat.apply() == []  # applied at package import already: idempotent
    from flax import nnx  # imports after the patch

    assert nnx.Linear(2, 3, rngs=nnx.Rngs(0))(jax.numpy.ones((1, 2))).shape == (1, 3)
