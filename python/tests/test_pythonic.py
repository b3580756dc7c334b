"""Python that behaves like Python: pickling, indexing, iteration, one container type, named results,
the namespace, unknown keywords."""

import copy
import pickle

import numpy as np
import pytest

import coilcal


@pytest.fixture(scope="module")
def model(cli_run):
    return coilcal.read_model(cli_run / "model.json")


@pytest.fixture(scope="module")
def cal(dataset, model):
    r = coilcal.read_responses(dataset / "responses.tsv")
    r.values[5, :] = np.nan
    return coilcal.calibrate(model, r, sensors=coilcal.read_channels(dataset / "channels.tsv"), verbose="error")


def test_model_pickles_and_deep_copies(model):
    pts = np.array([[0.01, 0.02, 0.03], [0.0, -0.01, 0.02]])
    for m in (pickle.loads(pickle.dumps(model)), copy.deepcopy(model), copy.copy(model)):
        assert isinstance(m, coilcal.Model)
        assert m.to_json() == model.to_json()
        np.testing.assert_array_equal(m.field(pts), model.field(pts))
        np.testing.assert_array_equal(m.coefficients, model.coefficients)
        assert m.coils == model.coils and m.lmax == model.lmax


def test_calibration_pickles_and_deep_copies(cal):
    for c in (pickle.loads(pickle.dumps(cal)), copy.deepcopy(cal)):
        assert c.channels == cal.channels and c.status == cal.status and c.messages == cal.messages
        np.testing.assert_array_equal(c.positions, cal.positions)
        np.testing.assert_array_equal(c.gains, cal.gains)


def test_calibration_is_indexed_by_name_mask_and_iterates(cal):
    assert isinstance(cal.status, list) and isinstance(cal.channels, list) and isinstance(cal.messages, list)
    assert isinstance(cal.gains, np.ndarray) and isinstance(cal.ok, np.ndarray) and cal.ok.dtype == bool
    ch = cal["S1A-bx"]
    assert isinstance(ch, coilcal.CalibrationChannel)
    assert ch.channel == "S1A-bx" and ch.gain == cal.gains[0] and ch.status == cal.status[0]
    np.testing.assert_array_equal(ch.position, cal.positions[0])
    assert cal[5].status == "bad-input" and cal[5].message
    assert cal[-1].channel == cal.channels[-1]
    good = cal[cal.ok]
    assert isinstance(good, coilcal.Calibration) and len(good) == len(cal) - 1
    assert "S1A-bx" in good and cal.channels[5] not in good
    np.testing.assert_array_equal(good.gains, cal.gains[cal.ok])
    assert good.fit is not None and len(good.fit["final_fit"]) == len(good)
    assert cal[["S1A-by", "S1A-bx"]].channels == ["S1A-by", "S1A-bx"]
    assert cal[:3].channels == cal.channels[:3]
    assert [c.channel for c in cal] == cal.channels
    with pytest.raises(KeyError, match="no channel"):
        cal["nope"]
    with pytest.raises(IndexError):
        cal[np.ones(3, bool)]
    with pytest.raises(IndexError):
        cal[len(cal)]


def test_to_dataframe_keeps_missing_messages_as_none(cal):
    pytest.importorskip("pandas")
    df = cal.to_dataframe()
    assert df["message"][0] is None
    assert isinstance(df["message"][5], str)


def test_compare_returns_a_named_result(dataset, cal):
    truth = coilcal.read_calibration(dataset / "truth.tsv")
    c = coilcal.compare(cal, truth)
    assert isinstance(c, coilcal.Comparison)
    assert isinstance(c.position_stats, coilcal.Stats)
    assert c.position_stats.rms == c.position_stats[1] == c["position_stats"][1]
    assert c.position_stats.count == int(cal.ok.sum())
    assert set(c.names) <= set(cal.channels) and c.rotation.shape == (3, 3)
    assert isinstance(c.status, list) and isinstance(c.position, np.ndarray)


def test_namespace_exports_only_the_api():
    for leaked in ("np", "os", "Optional", "dataclass", "logger", "name_list", "use_log_level"):
        assert not hasattr(coilcal, leaked), leaked
        assert leaked not in dir(coilcal)
    for name in coilcal.__all__:
        assert hasattr(coilcal, name), name
    public = {n for n in vars(coilcal) if not n.startswith("_")}
    assert public == set(coilcal.__all__), public ^ set(coilcal.__all__)
    assert set(coilcal.mne.__all__) == {n for n in vars(coilcal.mne) if not n.startswith("_")}


def test_unknown_keywords_are_errors(dataset, model):
    r = coilcal.read_responses(dataset / "responses.tsv")
    with pytest.raises(TypeError, match="unexpected keyword"):
        coilcal.calibrate(model, r, sensor=None)
    with pytest.raises(TypeError, match="unexpected keyword"):
        coilcal.fit_model(coilcal.read_mapping(dataset / "mapping.tsv"), lmx=5)
    with pytest.raises(TypeError, match="unexpected keyword"):
        coilcal.mne.apply_calibration_to_raw(None, None, 1.0, cpy=False)


def test_names_given_beside_a_responses_table_are_refused(dataset, model):
    """A Responses table names its own rows and columns: channel or excitation names given with it
    would be ignored, so they are refused, naming the keywords."""
    r = coilcal.read_responses(dataset / "responses.tsv")
    with pytest.raises(ValueError, match="channels and excitation_names"):
        coilcal.calibrate(model, r, channels=list(reversed(r.channels)))
    with pytest.raises(ValueError, match="do not give them too"):
        coilcal.calibrate(model, r, excitation_names=r.excitations)


def test_calibrate_takes_a_dataframe_of_responses(cli_run, dataset):
    pd = pytest.importorskip("pandas")
    model = coilcal.read_model(cli_run / "model.json")
    r = coilcal.read_responses(dataset / "responses.tsv")
    channels = coilcal.read_channels(dataset / "channels.tsv")
    df = pd.DataFrame(r.values, index=r.channels, columns=r.excitations)
    sd = pd.DataFrame(r.sd, index=r.channels, columns=r.excitations)
    a = coilcal.calibrate(model, r, sensors=channels, verbose="error")
    b = coilcal.calibrate(model, df, sensors=channels, responses_sd=sd, verbose="error")
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.gains, b.gains)
    with pytest.raises(ValueError, match="do not give channels"):
        coilcal.calibrate(model, df, channels=r.channels)
