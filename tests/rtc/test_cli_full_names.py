"""rtcd and rtcctl take options by their full names only: an abbreviation is an error
that names it, never a guess at which option was meant."""

import pytest

from rtc.cli import rtcctl, rtcd
from rtc.experiment import build_parser as experiment_parser
from rtc.loop_dataset import build_parser as loop_dataset_parser


@pytest.mark.parametrize("argv, full", [
    (["--time", "3", "status"], "--timeout"),
    (["loop", "close", "--at", "10"], "--at-frame"),
    (["record", "5", "--out", "x.fits", "--stream", "camwfs"], "--streams"),
    (["dataset", "--out", "d", "--frames", "5", "--control", "1600"], "--controlled-modes"),
])
def test_rtcctl_refuses_an_abbreviated_option(argv, full, capsys):
    parser = rtcctl.build_parser()
    full_argv = [full if a.startswith("--") and full.startswith(a) else a for a in argv]
    parser.parse_args(full_argv)            # the full name is taken
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(argv)
    assert exit_.value.code == 2
    bad = next(a for a in argv if a.startswith("--") and full.startswith(a))
    err = capsys.readouterr().err.splitlines()[-1]
    # named, with the option meant: not what follows from it (the word after it taken
    # for a command, a required option missing)
    assert bad != full and f"unrecognized option {bad}: options are taken by their full " \
        f"names (did you mean {full}?)" in err, err


def test_rtcd_and_its_jobs_refuse_abbreviated_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        rtcd.main(["start", "--conf", "configs/magaox.yaml"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "unrecognized option --conf: options are taken by " \
        "their full names (did you mean --config?)" in err, err
    with pytest.raises(SystemExit) as exit_:            # the value after it is not a command
        rtcctl.main(["--inst", "x", "status"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "unrecognized option --inst" in err and \
        "--instance" in err and "invalid choice" not in err, err
    with pytest.raises(SystemExit):                     # a misspelling, not a prefix
        rtcd.main(["check", "--confgi", "c.yaml"])
    assert "did you mean --config?" in capsys.readouterr().err
    for parser, argv in ((experiment_parser(), ["--config", "c.yaml", "--out", "o",
                                                "--reconstructor", "cnn=m.onnx", "--iter", "5"]),
                         (loop_dataset_parser(), ["--config", "c.yaml", "--out", "o",
                                                  "--reconstructor", "m.onnx", "--rep", "1"])):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert "unrecognized option --" in capsys.readouterr().err
