"""Which precision a device runs natively, and the demo defaults that follow it."""

import pytest

from latentshield import precision
from latentshield.demo import DemoConfig
from latentshield.demo.stages.training import wm_amp

AMD = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 avx avx2 fma

processor\t: 1
flags\t\t: fpu sse sse2 avx avx2 fma amx_bf16
"""
SAPPHIRE = "processor\t: 0\nflags\t\t: avx2 avx512f avx512_bf16 amx_tile amx_bf16\n"


def test_cpu_flags_reads_the_first_processor(tmp_path):
    (tmp_path / "amd").write_text(AMD)
    (tmp_path / "xeon").write_text(SAPPHIRE)
    (tmp_path / "none").write_text("processor: 0\n")
    assert precision.cpu_flags(tmp_path / "amd") == {"fpu", "sse", "sse2", "avx", "avx2", "fma"}
    assert {"amx_bf16", "avx512_bf16"} <= precision.cpu_flags(tmp_path / "xeon")
    assert precision.cpu_flags(tmp_path / "none") == frozenset()
    assert precision.cpu_flags(tmp_path / "missing") is None


def test_native_bfloat16_follows_the_cpu_flags(monkeypatch, tmp_path):
    read = precision.cpu_flags
    monkeypatch.setattr(precision, "cpu_flags", lambda: read(tmp_path / "cpuinfo"))
    for text, native in ((AMD, False), (SAPPHIRE, True)):
        (tmp_path / "cpuinfo").write_text(text)
        precision._cpu_native.cache_clear()
        assert precision.native_bfloat16("cpu") is native
    precision._cpu_native.cache_clear()
    assert precision.native_bfloat16("meta") is False


def test_the_quick_demo_trains_world_models_in_bfloat16_only_where_native(monkeypatch):
    quick = DemoConfig.quick()
    assert quick.wm_amp is None  # "where native"
    for native in (False, True):
        monkeypatch.setattr(precision, "_cpu_native", lambda n=native: n)
        assert wm_amp(quick) is native
        assert wm_amp(quick.replace(wm_amp=True)) is True  # an explicit choice stays
        assert wm_amp(quick.replace(wm_amp=False)) is False
    assert DemoConfig.tiny().wm_amp is False


def test_bfloat16_training_on_a_device_without_it_warns(monkeypatch, tmp_path, gap16_store):
    from latentshield.worldmodels import train as wm_train

    monkeypatch.setattr(wm_train, "native_bfloat16", lambda device: False)
    calls = []

    class Stop(Exception):
        pass

    def no_training(*args, **kwargs):  # the warning comes before the first step
        calls.append(1)
        raise Stop

    monkeypatch.setattr(wm_train, "to_batch", no_training)
    from latentshield.worldmodels.rssm import RSSMConfig

    store = gap16_store
    with pytest.warns(RuntimeWarning, match="no native bfloat16"), pytest.raises(Stop):
        wm_train.train_world_model(store, tmp_path / "wm",
                                   RSSMConfig.tiny(amp=True, ae_pretrain_steps=0))
    assert calls == [1]


def test_wm_amp_is_checked():
    with pytest.raises(ValueError, match="wm_amp"):
        DemoConfig.tiny(wm_amp="yes")
