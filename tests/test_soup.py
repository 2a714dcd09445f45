import dataclasses
import json

import jax
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.training import checkpointing
from c2f_jax.training.soup import average_params, graft, main, soup, soup_checkpoints

TINY = get_config("tiny")


def _two_heads():
    """Two tiny parameter sets sharing encoder and overlap head, with different descriptors."""
    net = Network(TINY)
    a = net.init(jax.random.key(1))
    b = {**a, "descriptor": net.init(jax.random.key(2))["descriptor"]}
    return a, b


def test_average_is_the_elementwise_mean_and_a_fixed_point():
    a, b = _two_heads()
    mean = average_params([a["descriptor"], b["descriptor"]])
    for m, x, y in zip(*(jax.tree.leaves(t) for t in (mean, a["descriptor"], b["descriptor"]))):
        np.testing.assert_allclose(m, (np.asarray(x) + np.asarray(y)) / 2, rtol=1e-6, atol=1e-7)
    same = average_params([a, a, a])
    jax.tree.map(lambda p, q: np.testing.assert_allclose(p, q, rtol=1e-6), same, a)


def test_soup_averages_only_the_named_network():
    a, b = _two_heads()
    merged = soup([a, b])
    jax.tree.map(np.testing.assert_array_equal, merged["encoder"], a["encoder"])
    jax.tree.map(np.testing.assert_array_equal, merged["overlap"], a["overlap"])
    pairs = zip(jax.tree.leaves(merged["descriptor"]), jax.tree.leaves(a["descriptor"]))
    assert any(not np.array_equal(m, x) for m, x in pairs)


def test_soup_refuses_heads_of_different_encoders_and_unknown_networks():
    a, b = _two_heads()
    other = {**b, "encoder": Network(TINY).init(jax.random.key(3))["encoder"]}
    with pytest.raises(ValueError, match="another 'encoder'"):
        soup([a, other])
    with pytest.raises(ValueError, match="unknown networks"):
        soup([a, b], networks=("decoder",))
    with pytest.raises(ValueError, match="another structure"):
        average_params([a["descriptor"], a["overlap"]])


def test_soup_checkpoints_round_trip_and_cli(tmp_path, capsys):
    a, b = _two_heads()
    checkpointing.export_pretrained(tmp_path / "a", TINY, a, {"best_step": 1}, "float16")
    checkpointing.export_pretrained(tmp_path / "b", TINY, b, {"best_step": 2}, "float16")
    main([str(tmp_path / "out"), str(tmp_path / "a"), str(tmp_path / "b")])
    assert "descriptor averaged over 2 checkpoints" in capsys.readouterr().out
    config, loaded = checkpointing.load_pretrained(str(tmp_path / "out"))
    assert config == TINY
    _, la = checkpointing.load_pretrained(str(tmp_path / "a"))
    _, lb = checkpointing.load_pretrained(str(tmp_path / "b"))
    expected = soup([la, lb])
    # stored at the parents' float16
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, atol=1e-3), loaded, expected)
    record = json.loads((tmp_path / "out" / checkpointing.CONFIG_FILE).read_text())["training"]
    assert record["best_step"] == 1
    assert [p["best_step"] for p in record["soup"]["parents"]] == [1, 2]
    assert {str(v.dtype) for v in np.load(tmp_path / "out" / "params.npz").values()} == {"float16"}
    with pytest.raises(SystemExit, match="neither an exported checkpoint folder"):
        main([str(tmp_path / "x"), str(tmp_path / "a"), str(tmp_path / "missing")])
    before = (tmp_path / "a" / "params.npz").read_bytes()
    with pytest.raises(SystemExit, match="already holds a checkpoint"):
        main([str(tmp_path / "a"), str(tmp_path / "a"), str(tmp_path / "b")])
    assert (tmp_path / "a" / "params.npz").read_bytes() == before
    with pytest.raises(ValueError, match="at least two"):
        soup_checkpoints(tmp_path / "x", [tmp_path / "a"])
    other_config = dataclasses.replace(TINY, top_k=TINY.top_k + 1)
    checkpointing.export_pretrained(tmp_path / "s", other_config, b)
    with pytest.raises(ValueError, match="another model config"):
        soup_checkpoints(tmp_path / "x", [tmp_path / "a", tmp_path / "s"])


def test_graft_takes_the_donor_network_over_other_encoders_and_cli(tmp_path, capsys):
    a, b = _two_heads()
    donor = {**b, "encoder": Network(TINY).init(jax.random.key(3))["encoder"]}
    grafted = graft(a, donor)
    jax.tree.map(np.testing.assert_array_equal, grafted["descriptor"], donor["descriptor"])
    jax.tree.map(np.testing.assert_array_equal, grafted["encoder"], a["encoder"])
    with pytest.raises(ValueError, match="unknown networks"):
        graft(a, donor, networks=("decoder",))
    with pytest.raises(ValueError, match="another structure"):
        graft(a, {**donor, "descriptor": a["overlap"]})
    checkpointing.export_pretrained(tmp_path / "a", TINY, a, {"best_step": 1}, "float16")
    checkpointing.export_pretrained(tmp_path / "d", TINY, donor, {"best_step": 2}, "float16")
    main([str(tmp_path / "out"), str(tmp_path / "a"), str(tmp_path / "d"), "--graft"])
    assert "descriptor of" in capsys.readouterr().out
    _, loaded = checkpointing.load_pretrained(str(tmp_path / "out"))
    _, la = checkpointing.load_pretrained(str(tmp_path / "a"))
    _, ld = checkpointing.load_pretrained(str(tmp_path / "d"))
    jax.tree.map(np.testing.assert_array_equal, loaded, graft(la, ld))
    record = json.loads((tmp_path / "out" / checkpointing.CONFIG_FILE).read_text())["training"]
    assert [p["best_step"] for p in record["graft"]["parents"]] == [1, 2]
    with pytest.raises(SystemExit, match="a base and a donor"):
        main([str(tmp_path / f) for f in ("x", "a", "d", "a")] + ["--graft"])


def test_stack_makes_an_ensemble_whose_descriptor_concatenates_the_heads(tmp_path, capsys):
    a, b = _two_heads()
    checkpointing.export_pretrained(tmp_path / "a", TINY, a, {"best_step": 1})
    checkpointing.export_pretrained(tmp_path / "b", TINY, b, {"best_step": 2})
    main([str(tmp_path / "out"), str(tmp_path / "a"), str(tmp_path / "b"), "--stack"])
    assert "as one ensemble" in capsys.readouterr().out
    config, loaded = checkpointing.load_pretrained(str(tmp_path / "out"))
    assert (
        config.descriptor.members == 2 and config.descriptor.output_dim == 2 * TINY.descriptor.dim
    )
    assert dataclasses.replace(config.descriptor, members=1) == TINY.descriptor
    net, single = Network(config), Network(TINY)
    feat = np.random.default_rng(0).normal(size=(3, *TINY.feature_shape)).astype(np.float32)
    feat[0, :2] = 0.0  # a few empty cells
    joint = np.asarray(net.describe(loaded, feat))
    heads = [np.asarray(single.describe(p, feat)) for p in (a, b)]
    np.testing.assert_allclose(joint, np.concatenate(heads, -1) / np.sqrt(2), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(joint, axis=-1), 1.0, atol=1e-6)
    # squared distances are the heads' mean
    d2 = np.sum((joint[0] - joint[1]) ** 2)
    np.testing.assert_allclose(d2, np.mean([np.sum((h[0] - h[1]) ** 2) for h in heads]), rtol=1e-5)
    record = json.loads((tmp_path / "out" / checkpointing.CONFIG_FILE).read_text())["training"]
    assert [p["best_step"] for p in record["stack"]["parents"]] == [1, 2]
    with pytest.raises(ValueError, match="descriptors only"):
        soup_checkpoints(
            tmp_path / "x", [tmp_path / "a", tmp_path / "b"], ("overlap",), mode="stack"
        )
    with pytest.raises(ValueError, match="an ensemble already"):
        soup_checkpoints(tmp_path / "x", [tmp_path / "out", tmp_path / "out"], mode="stack")
    other = {**b, "encoder": Network(TINY).init(jax.random.key(3))["encoder"]}
    checkpointing.export_pretrained(tmp_path / "o", TINY, other)
    with pytest.raises(SystemExit, match="another 'encoder'"):
        main([str(tmp_path / "x"), str(tmp_path / "a"), str(tmp_path / "o"), "--stack"])


def test_an_ensemble_draws_each_member_apart_and_needs_one_member_at_least():
    config = dataclasses.replace(TINY, descriptor=dataclasses.replace(TINY.descriptor, members=2))
    params = Network(config).init(jax.random.key(0))["descriptor"]
    assert set(params) == {"member0", "member1"}
    first, second = (jax.tree.leaves(params[m]) for m in ("member0", "member1"))
    assert any(not np.array_equal(x, y) for x, y in zip(first, second))
    with pytest.raises(ValueError, match="members must be >= 1"):
        dataclasses.replace(TINY.descriptor, members=0)
