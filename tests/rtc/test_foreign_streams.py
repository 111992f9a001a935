"""rtcd with streams other programs own: CACAO drop-in, external DM channels."""

import os
import time

import numpy as np
import pytest
import yaml

from models.linear import LinearModel
from models.metadata import mode_description
from models.preprocess import PreprocessParams, Preprocessor
from streams import Stream

from rtc_helpers import write_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _cacao_model(path, n_modes=10):
    """A linear model for aol1_imWFS2: crops at offsets 0 and 60, no flux normalisation."""
    params = PreprocessParams(crop_centres=[(31.5, 31.5), (31.5, 91.5), (91.5, 31.5),
                                            (91.5, 91.5)], crop_size=64, norm_constant=1.0,
                              flux_normalise=False)
    mask = np.zeros((4, 64, 64), bool)
    mask[:, 4:60, 4:60] = True
    R = np.random.default_rng(0).normal(size=(int(mask.sum()), n_modes)).astype(np.float32)
    LinearModel(R, np.zeros((4, 64, 64), np.float32), mask, params,
                mode_description("fourier", n_modes)).save(path)
    return LinearModel.load(path)


def test_cacao_drop_in_reads_imwfs2_and_writes_the_existing_modeval(rtcd_factory, rtc_env,
                                                                     tmp_path):
    model = _cacao_model(str(tmp_path / "cacao.npz"))
    # what CACAO provides: its preprocessed image and the modal filter's input stream
    imwfs2 = Stream.create("aol1_imWFS2", (124, 124), np.float32)
    modeval = Stream.create("aol1_modevalWFS", (10,), np.float32)
    inode = modeval.inode
    with open(ROOT + "/configs/magaox-cacao.yaml") as f:
        cfg = yaml.safe_load(f)
    cfg["instance"] = "test"
    cfg["reconstructor"]["model"] = str(tmp_path / "cacao.npz")
    cfg["reconstructor"]["process"] = {"threads": 1}
    cfg_path = tmp_path / "cacao.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    d = rtcd_factory(str(cfg_path))
    st = d.wait_running()
    assert set(st["processes"]) == {"reconstructor"}
    rng = np.random.default_rng(1)
    pre = Preprocessor(model.preprocess_params, (124, 124))
    reader = modeval.reader()
    for k in range(20):
        frame = rng.normal(size=(124, 124)).astype(np.float32) * 1e-3   # near-zero total
        imwfs2.write(frame)
        reader.wait(5)
        assert reader.stream.cnt1 == k + 1        # tied to the input frame
        np.testing.assert_allclose(modeval.data, model.apply(pre(frame).copy()), rtol=1e-4,
                                   atol=1e-6)
    reader.close()
    with pytest.raises(Exception, match="no controller process"):
        d.call("gain", value=0.3)
    d.stop()
    # rtcd wrote CACAO's stream in place and left both where they were
    assert os.stat(modeval.path).st_ino == inode
    assert Stream.open("aol1_imWFS2").cnt0 == 20
    imwfs2.destroy()
    modeval.destroy()


def test_external_dm_channels_are_written_not_replaced(rtcd_factory, rtc_env, assets,
                                                      tmp_path):
    # the MagAO-X DM apps own the channels; rtcd writes the loop channels only
    tw = Stream.create("dm01disp03", (50, 50), np.float32)
    wf = Stream.create("dm00disp03", (11, 11), np.float32)
    inodes = (tw.inode, wf.inode)
    cfg = write_config(tmp_path / "ext.yaml", assets,
                       dms={"woofer": {"driver": "external"}, "tweeter": {"driver": "external"}})
    d = rtcd_factory(cfg)
    st = d.wait_running()
    assert "tweeter" not in st["processes"] and "woofer" not in st["processes"]
    d.call("loop", state="close")
    time.sleep(0.5)
    assert tw.cnt0 > 10 and wf.cnt0 > 10
    assert np.any(tw.data != 0)
    d.stop()
    assert (os.stat(tw.path).st_ino, os.stat(wf.path).st_ino) == inodes
    assert not os.path.exists(os.path.join(rtc_env["shm"], "dm01disp.im.shm"))
    tw.destroy()
    wf.destroy()


def test_magaox_config_on_this_machine_names_every_missing_sdk(rtc_env):
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "start", "--config",
                        ROOT + "/configs/magaox.yaml"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1
    for fragment in ("libpdv", "camera.driver", "asdk", "dms.woofer.driver", "bmc",
                     "dms.tweeter.driver", "--simulate"):
        assert fragment in r.stderr, (fragment, r.stderr)
    assert os.listdir(rtc_env["shm"]) == [] and os.listdir(rtc_env["run"]) == []
