"""Maps: a saved database answers as the recognizer that built it; wrong weights, configs and
files are refused by name; an interrupted save keeps the previous map; a map in parts loads as
the whole."""

import functools
import json

import jax
import numpy as np
import pytest
from toyseq import ToySequence, tiny_network

from c2f_jax import maps
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig

MAPPED = 30  # scans in the map; the toy's later lap queries it
BARE = dict(tie_margin=0.0, context_weight=0.0, select_context_extra=0, aligned_weight=0.0)


@functools.lru_cache
def scans():
    seq = ToySequence()
    return [seq[i] for i in range(len(seq))]


def config(**changes) -> RecognizerConfig:
    return RecognizerConfig(k=4, num_ranked=6, exclude=10, **changes)


@functools.lru_cache
def built(**changes) -> PlaceRecognizer:
    net, params = tiny_network()
    rec = PlaceRecognizer(net, params, config(**changes))
    for scan in scans()[:MAPPED]:
        rec.process(scan)
    return rec


def assert_same_answers(a: PlaceRecognizer, b: PlaceRecognizer, queries=range(MAPPED, 45, 5)):
    for i in queries:
        x, y = a.query(scans()[i], exclude=0), b.query(scans()[i], exclude=0)
        np.testing.assert_array_equal(x.candidates, y.candidates)
        np.testing.assert_array_equal(x.ranking, y.ranking)
        np.testing.assert_array_equal(x.taus, y.taus)
        np.testing.assert_array_equal(x.ranking_scores, y.ranking_scores)


@pytest.mark.parametrize("storage", ["float32", "bfloat16", "int8"])
def test_a_loaded_map_answers_as_the_recognizer_that_built_it(tmp_path, storage):
    net, params = tiny_network()
    rec = built(storage=storage)
    path = rec.save(tmp_path / "town.npz")
    loaded = PlaceRecognizer.load(path, net, params)
    assert len(loaded) == MAPPED and loaded.config == rec.config
    assert_same_answers(rec, loaded)
    assert loaded.process(scans()[MAPPED]).index == MAPPED  # new scans follow the map's rows
    assert len(loaded) == MAPPED + 1 and len(rec) == MAPPED


def test_a_config_that_needs_fewer_keys_drops_the_others(tmp_path):
    net, params = tiny_network()
    path = built().save(tmp_path / "town.npz")
    loaded = PlaceRecognizer.load(path, net, params, config(**BARE))
    assert set(loaded._store.data) == {"desc", "entry"}
    assert_same_answers(built(**BARE), loaded)


def test_a_map_saved_in_parts_loads_as_the_whole(tmp_path):
    net, params = tiny_network()
    rec = PlaceRecognizer(net, params, config())
    parts = []
    for i, scan in enumerate(scans()[:MAPPED]):
        rec.process(scan)
        if i + 1 in (7, 20, MAPPED):
            start = 0 if not parts else int(parts[-1].stem.split("-")[1])
            parts.append(maps.save_map(rec, tmp_path / f"part-{i + 1}.npz", start=start))
    loaded = PlaceRecognizer.load(parts, net, params)
    assert len(loaded) == MAPPED and loaded.config == rec.config
    assert_same_answers(built(), loaded)
    with pytest.raises(maps.MapError, match=r"part-30\.npz: a map part from row 20, but the parts"):
        PlaceRecognizer.load([parts[0], parts[2]], net, params)
    with pytest.raises(maps.MapError, match=r"part-20\.npz: a map part from row 7; load the"):
        PlaceRecognizer.load(parts[1:], net, params)
    with pytest.raises(maps.MapError, match=r"part-30\.npz: no scans from row 30"):
        maps.save_map(rec, parts[2], start=MAPPED)
    other = PlaceRecognizer(net, params, config(**BARE))
    for scan in scans()[:MAPPED]:
        other.add(scan)
    foreign = maps.save_map(other, tmp_path / "foreign.npz", start=7)
    with pytest.raises(maps.MapError, match=r"foreign\.npz: a part of another map than .*part-7"):
        PlaceRecognizer.load([parts[0], foreign], net, params)


def test_a_config_that_needs_keys_the_map_lacks_is_refused(tmp_path):
    net, params = tiny_network()
    path = built(**BARE).save(tmp_path / "bare.npz")
    with pytest.raises(
        maps.MapError, match=r"bare\.npz: .* no 'context', 'structure' per .*tie_margin=0\.0"
    ):
        PlaceRecognizer.load(path, net, params, config())


def test_other_storage_is_refused(tmp_path):
    net, params = tiny_network()
    path = built().save(tmp_path / "town.npz")
    with pytest.raises(
        maps.MapError,
        match=r"town\.npz: 'entry' is stored per scan as float32.*int8.*storage='float32'",
    ):
        PlaceRecognizer.load(path, net, params, config(storage="int8"))


def test_other_weights_are_refused(tmp_path):
    net, params = tiny_network()
    path = built().save(tmp_path / "town.npz")
    other = net.init(jax.random.key(1))
    assert maps.params_fingerprint(other) != maps.params_fingerprint(params)
    assert maps.params_fingerprint(params) == maps.params_fingerprint(jax.tree.map(np.copy, params))
    with pytest.raises(maps.MapError, match=r"town\.npz: built with other weights"):
        PlaceRecognizer.load(path, net, other)


def test_files_that_are_no_map_are_refused_by_name(tmp_path):
    net, params = tiny_network()
    with pytest.raises(FileNotFoundError, match="missing.npz: no such map file"):
        PlaceRecognizer.load(tmp_path / "missing.npz", net, params)
    (tmp_path / "noise.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(maps.MapError, match=r"noise\.npz: not a readable c2f-jax map"):
        PlaceRecognizer.load(tmp_path / "noise.npz", net, params)
    np.savez(tmp_path / "arrays.npz", desc=np.zeros((3, 8)))
    with pytest.raises(maps.MapError, match=r"arrays\.npz: not a readable c2f-jax map"):
        PlaceRecognizer.load(tmp_path / "arrays.npz", net, params)
    with pytest.raises(maps.MapError, match="holds no scans"):
        PlaceRecognizer(net, params, config()).save(tmp_path / "empty.npz")


def test_an_interrupted_save_keeps_the_previous_map(tmp_path, monkeypatch):
    net, params = tiny_network()
    small = PlaceRecognizer(net, params, config(**BARE))
    for scan in scans()[:12]:
        small.add(scan)
    path = small.save(tmp_path / "town.npz")
    real_savez = np.savez

    def killed_midway(file, **arrays):
        real_savez(file, **dict(list(arrays.items())[:1]))
        raise KeyboardInterrupt

    monkeypatch.setattr(maps.np, "savez", killed_midway)
    with pytest.raises(KeyboardInterrupt):
        built(**BARE).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["town.npz"]  # no temp file left
    assert len(PlaceRecognizer.load(path, net, params)) == 12


def test_an_evaluation_saves_its_map_when_asked(tmp_path):
    from toyseq import toy_eval_config

    from c2f_jax import evaluation

    seq = ToySequence(laps=1, per_lap=24)
    config = toy_eval_config(tmp_path, mode="ad", save_map=True, plots=False)
    with pytest.warns(UserWarning, match="untrained"):
        folder, _ = evaluation.evaluate(config, sequence=seq)
        net, params = evaluation.load_model(config)
    loaded = PlaceRecognizer.load(folder / "map.npz", net, params)
    assert len(loaded) == len(seq)
    assert loaded.config == evaluation.recognizer_config(config, len(seq))


def test_a_map_with_a_config_this_version_cannot_use_is_refused(tmp_path):
    import json

    net, params = tiny_network()
    path = built(**BARE).save(tmp_path / "town.npz")
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(str(arrays["meta"]))
    for changes, message in (
        ({"mode": "fast"}, r"town\.npz: its recognizer config is not valid: mode must be one of"),
        ({"novelty": 1}, r"town\.npz: recognizer config fields this version does not know"),
    ):
        changed = {**meta, "recognizer": {**meta["recognizer"], **changes}}
        np.savez(path, **{**arrays, "meta": np.asarray(json.dumps(changed))})
        with pytest.raises(maps.MapError, match=message):
            PlaceRecognizer.load(path, net, params)
    np.savez(path, **{**arrays, "meta": np.asarray(json.dumps({**meta, "format": "other/9"}))})
    with pytest.raises(maps.MapError, match=r"town\.npz: map format 'other/9'"):
        PlaceRecognizer.load(path, net, params)
    np.savez(path, **{**arrays, "meta": np.asarray(json.dumps({"format": maps.FORMAT}))})
    with pytest.raises(maps.MapError, match=r"town\.npz: a damaged map .*'size'"):
        PlaceRecognizer.load(path, net, params)


def test_a_map_saved_before_a_config_field_existed_loads_as_it_was_built(tmp_path):
    """A record without ``select_context_extra`` (maps of the thirty-second session) was built
    by a recognizer that verified the descriptor's first ``k``, and loads as that one; one
    without ``pose_yaws`` (before the thirty-sixth), which changes no match, gets the default."""
    net, params = tiny_network()
    path = built(**BARE).save(tmp_path / "old.npz")
    with np.load(path) as f:
        arrays = {name: f[name] for name in f.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["recognizer"]["select_context_extra"], meta["recognizer"]["pose_yaws"]
    arrays["meta"] = np.asarray(json.dumps(meta))
    np.savez(path, **arrays)
    loaded = PlaceRecognizer.load(path, net, params)
    assert loaded.config.select_context_extra == 0 and loaded.config == built(**BARE).config
    assert loaded.config.pose_yaws == RecognizerConfig.pose_yaws
    assert_same_answers(built(**BARE), loaded)
