"""Reliability of ``grip sweep`` and ``grip bench`` against bad input: every row is a bad
sweep file (or option) and the one ``grip: error: FILE[:LINE]: KEY: VALUE: expected ...``
line it must give, exit status 2, no traceback, and every file that was there before (the
sweep file, its base config, a storage, an earlier report or bench JSON, a checkpoint)
byte-identical after, with nothing new written. Each is refused before any trial or bench
part runs, so the table trains nothing."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import grip_in_process
from reliability_harness import Case, assert_unchanged, check_error, snapshot

ROOT = Path(__file__).resolve().parents[2]
S = r"s\.yaml"  # the sweep file of every row, as the message names it
EXPECTED_MAPPING = "expected a mapping"


def good_sweep(tmp: Path) -> dict[str, Any]:
    """A valid sweep file's values (the rows change one of them)."""
    return {
        "study": "tiny", "base_config": str(tmp / "base.yaml"), "epochs": 1, "n_trials": 1,
        "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "runs_dir": str(tmp / "runs"), "heartbeat_s": 5,
        "space": {"data.d_close": {"type": "float", "low": 0.0, "high": 10.0},
                  "model.net.init_args.r": {"type": "categorical", "choices": [2, 4]}},
    }


def space(**param: Any) -> dict[str, Any]:
    """A sweep file whose one parameter (data.d_close) is ``param``."""
    return {"space": {"data.d_close": param}}


#: (the case, the sweep file: values over the good ones, raw bytes, or None for the good one)
ROWS: list[tuple[Case, Any]] = [
    # -- ranges a trial would fail on (once with no message and exit status 0)
    (Case("high-inf", ("sweep", "{s}"),
          message=rf"{S}:\d+: space\.data\.d_close\.high: \.inf: expected a finite number$"),
     space(type="float", low=0, high=math.inf)),
    (Case("low-nan", ("sweep", "{s}"),
          message=rf"{S}:\d+: space\.data\.d_close\.low: \.nan: expected a finite number$"),
     space(type="float", low=math.nan, high=1)),
    (Case("low-minus-inf", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.low: -\.inf: expected a finite number$"),
     space(type="float", low=-math.inf, high=1)),
    (Case("step-zero", ("sweep", "{s}"),
          message=rf"{S}:\d+: space\.data\.d_close\.step: 0: expected a finite number > 0"),
     space(type="float", low=0, high=5, step=0)),
    (Case("step-negative", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.step: -0\.5: expected a finite number > 0"),
     space(type="float", low=0, high=5, step=-0.5)),
    (Case("step-over-range", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.step: 6: expected at most high - low \(5\)$"),
     space(type="float", low=0, high=5, step=6)),
    (Case("low-above-high", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.high: 1: expected a number above low \(5\): the "
                  r"range is empty$"),
     space(type="float", low=5, high=1)),
    (Case("log-low-zero", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.low: 0: expected a number > 0 \(a log range\)$"),
     space(type="float", low=0, high=5, log=True)),
    (Case("log-with-step", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.step: 1: expected no step with log: true"),
     space(type="float", low=1, high=5, log=True, step=1)),
    (Case("int-half-bound", ("sweep", "{s}"),
          message=r"space\.model\.net\.init_args\.num_blocks\.high: 2\.5: expected an integer"),
     {"space": {"model.net.init_args.num_blocks": {"type": "int", "low": 1, "high": 2.5}}}),
    (Case("choices-empty", ("sweep", "{s}"),
          message=rf"{S}:\d+: space\.data\.d_close\.choices: \[\]: expected a non-empty list"),
     space(type="categorical", choices=[])),
    (Case("choices-nested", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.choices: \[\[1, 2\]\]: expected a non-empty list of "
                  r"numbers, strings"),
     space(type="categorical", choices=[[1, 2]])),
    # -- a value of the wrong type
    (Case("low-string", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.low: 'zero': expected a finite number$"),
     space(type="float", low="zero", high=1)),
    (Case("log-string", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.log: 'yes': expected true or false$"),
     space(type="float", low=1, high=2, log="yes")),
    (Case("param-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: space\.data\.d_close: 'wide': {EXPECTED_MAPPING}: type:"),
     {"space": {"data.d_close": "wide"}}),
    (Case("param-type-missing", ("sweep", "{s}"),
          message=r"space\.data\.d_close\.type: missing: expected one of float, int, "
                  r"categorical$"),
     space(low=0, high=1)),
    (Case("space-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: space: 'all': {EXPECTED_MAPPING} of config keys"),
     {"space": "all"}),
    (Case("space-list", ("sweep", "{s}"),
          message=rf"{S}:\d+: space: \[data\.d_close\]: {EXPECTED_MAPPING}"),
     {"space": ["data.d_close"]}),
    (Case("epochs-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: epochs: '3': expected an integer >= 1$"),
     {"epochs": "3"}),
    (Case("n-trials-zero", ("sweep", "{s}"),
          message=rf"{S}:\d+: n_trials: 0: expected an integer >= 1$"),
     {"n_trials": 0}),
    (Case("heartbeat-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: heartbeat_s: 'often': expected an integer >= 1"),
     {"heartbeat_s": "often"}),
    (Case("sampler-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: sampler: 'tpe': {EXPECTED_MAPPING} \(name: tpe\|random\|grid"),
     {"sampler": "tpe"}),
    (Case("pruner-list", ("sweep", "{s}"),
          message=rf"{S}:\d+: pruner: \[median\]: {EXPECTED_MAPPING}"),
     {"pruner": ["median"]}),
    (Case("objective-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: objective: 'val/wsade': {EXPECTED_MAPPING} \(metric, direction\)"),
     {"objective": "val/wsade"}),
    (Case("sampler-seed-huge", ("sweep", "{s}"),
          message=r"sampler\.seed: 4294967296: expected an integer from 0 to 4294967295$"),
     {"sampler": {"name": "random", "seed": 2**32}}),
    (Case("startup-trials-string", ("sweep", "{s}"),
          message=r"sampler\.n_startup_trials: 'five': expected an integer >= 0$"),
     {"sampler": {"name": "tpe", "n_startup_trials": "five"}}),
    (Case("threshold-no-bound", ("sweep", "{s}"),
          message=r"pruner\.name: 'threshold': expected pruner\.lower or pruner\.upper"),
     {"pruner": {"name": "threshold"}}),
    (Case("threshold-bound-string", ("sweep", "{s}"),
          message=r"pruner\.upper: 'high': expected a finite number or null$"),
     {"pruner": {"name": "threshold", "upper": "high"}}),
    (Case("fit-args-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: fit_args: '--trainer\.max_epochs=1': expected a list of strings"),
     {"fit_args": "--trainer.max_epochs=1"}),
    (Case("seeds-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: seeds: '0,1': expected a non-empty list of distinct integers"),
     {"seeds": "0,1"}),
    (Case("folds-string", ("sweep", "{s}"),
          message=rf"{S}:\d+: folds: 'two': expected an integer >= 2 \(or 0: none\)$"),
     {"folds": "two"}),
    (Case("runs-dir-list", ("sweep", "{s}"),
          message=rf"{S}:\d+: runs_dir: \[runs\]: expected a folder path$"),
     {"runs_dir": ["runs"]}),
    (Case("study-null", ("sweep", "{s}"),
          message=rf"{S}:\d+: study: null: expected a name of letters, digits"),
     {"study": None}),
    (Case("study-path", ("sweep", "{s}"),
          message=rf"{S}:\d+: study: '\.\./elsewhere': expected a name of letters, digits"),
     {"study": "../elsewhere"}),
    (Case("metric-number", ("sweep", "{s}"),
          message=r"objective\.metric: 5: expected a validation metric \(val/\.\.\.\)$"),
     {"objective": {"metric": 5}}),
    (Case("grid-with-range", ("sweep", "{s}"),
          message=r"sampler\.name: 'grid': expected categorical parameters only"),
     {"sampler": {"name": "grid"}}),
    (Case("unknown-key", ("sweep", "{s}"),
          message=rf"{S}:\d+: trials: 3: unknown key \(expected one of study, .*\); did you "
                  r"mean 'n_trials'\?$"),
     {"trials": 3}),
    # -- the base config
    (Case("base-config-list", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: \[.*base\.yaml\]: expected a path to a YAML config"),
     {"base_config": ["{tmp}/base.yaml"]}),
    (Case("base-config-missing", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: '.*nothing\.yaml': expected a path to a YAML config "
                  r"file \(not found\)$"),
     {"base_config": "{tmp}/nothing.yaml"}),
    (Case("base-config-folder", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: '.*': expected a file, not a folder$"),
     {"base_config": "{tmp}"}),
    (Case("base-config-binary", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: '.*blob\.bin': not a UTF-8 text file \(byte 0x\w+ at "
                  r"offset \d+\): expected a YAML config"),
     {"base_config": "{tmp}/blob.bin"}),
    (Case("base-config-bad-yaml", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: '.*broken\.yaml': not valid YAML \(.*\) at line \d+: "
                  r"expected a YAML config"),
     {"base_config": "{tmp}/broken.yaml"}),
    (Case("base-config-a-list", ("sweep", "{s}"),
          message=rf"{S}:\d+: base_config: '.*list\.yaml': holds \[1, 2\]: expected a YAML "
                  r"config mapping"),
     {"base_config": "{tmp}/list.yaml"}),
    # -- the sweep file itself
    (Case("binary-file", ("sweep", "{s}"),
          message=rf"{S}: not a UTF-8 text file \(byte 0x\w+ at offset \d+\): expected a YAML "
                  r"sweep file$"),
     b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe"),
    (Case("invalid-yaml", ("sweep", "{s}"),
          message=rf"{S}:\d+: not valid YAML \(.*\): expected a YAML sweep file$"),
     b"study: tiny\nspace: [data.d_close,\nepochs: 2\n"),
    (Case("empty-file", ("sweep", "{s}"),
          message=rf"{S}: empty: {EXPECTED_MAPPING} with study, base_config, space"),
     b""),
    (Case("top-level-list", ("sweep", "{s}"),
          message=rf"{S}: \[study, space\]: {EXPECTED_MAPPING} with study"),
     b"- study\n- space\n"),
    (Case("key-twice", ("sweep", "{s}"),
          message=rf"{S}:2: epochs: given twice \(first at line 1\): expected each key once$"),
     b"epochs: 1\nepochs: 2\n"),
    (Case("not-there", ("sweep", "{tmp}/none.yaml"),
          message=r"none\.yaml: sweep file not found$"), None),
    # -- options, and a good file whose study cannot be written or read
    (Case("study-option-path", ("sweep", "{s}", "--study", "../../x"),
          message=r"^grip: error: --study: '\.\./\.\./x': expected a name of letters"), None),
    (Case("timeout-nan", ("sweep", "{s}", "--timeout", "nan"),
          message=r"error: sweep: argument --timeout: expected a number of seconds > 0, got "
                  r"'nan'"), None),
    (Case("out-without-report", ("sweep", "{s}", "--out", "{tmp}/plots"),
          message=r"--out: '.*plots': expected --report with it"), None),
    (Case("report-out-a-file", ("sweep", "{s}", "--report", "--out", "{tmp}/results.json"),
          message=r"--out: .*results\.json: is a file \(expected an output folder\)$"), None),
    (Case("report-storage-missing", ("sweep", "{s}", "--report", "--storage",
                                     "sqlite:///{tmp}/absent/optuna.db"),
          message=r"storage: 'sqlite:///.*absent/optuna\.db': no such file: expected the "
                  r"storage of a study"), None),
    (Case("report-study-missing", ("sweep", "{s}", "--report", "--storage",
                                   "sqlite:///{tmp}/store/optuna.db", "--out",
                                   "{tmp}/report"),
          message=r"storage: 'sqlite:///.*store/optuna\.db': no study named 'tiny' \(it holds "
                  r"'other'; --study picks one\)$"), None),
    (Case("storage-a-folder", ("sweep", "{s}", "--storage", "sqlite:///{tmp}/store"),
          message=r"storage: 'sqlite:///.*store': expected an SQLite file path \(.*store: is a "
                  r"folder"), None),
    (Case("runs-dir-a-file", ("sweep", "{s}"),
          message=rf"{S}:\d+: runs_dir: '.*results\.json': expected a folder for the study's "
                  r"runs \(.*results\.json: is a file"),
     {"runs_dir": "{tmp}/results.json"}),
    # -- grip bench: refused before any part runs
    (Case("bench-json-folder", ("bench", "prepare", "--raw", "{tmp}", "--json", "{tmp}/report"),
          message=r"^grip: error: --json: .*report: is a folder \(expected an output file "
                  r"path\)$"), None),
    (Case("bench-json-under-a-file", ("bench", "prepare", "--raw", "{tmp}", "--json",
                                      "{tmp}/results.json/new.json"),
          message=r"--json: .*results\.json: is a file \(expected a folder, to hold "
                  r"new\.json\)$"), None),
    (Case("bench-json-is-the-ckpt", ("bench", "infer", "--raw", "{tmp}", "--ckpt",
                                     "{tmp}/model.ckpt", "--json", "{tmp}/model.ckpt"),
          message=r"--json: .*model\.ckpt: is an input of this command"), None),
    (Case("bench-unknown-part", ("bench", "prepare", "fastest", "--json", "{tmp}/results.json"),
          message=r"^grip: error: part: 'fastest': expected one of startup, prepare, "), None),
    (Case("bench-raw-missing", ("bench", "prepare", "--raw", "{tmp}/no_raw", "--json",
                                "{tmp}/results.json"),
          message=r"^grip: error: --raw: '.*no_raw': expected the raw ApolloScape folder "
                  r"\(not found\)$"), None),
]


@pytest.fixture(scope="module")
def storage_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An SQLite storage holding one study, ``other`` (made once: optuna takes ~0.5 s)."""
    import optuna

    db = tmp_path_factory.mktemp("store") / "optuna.db"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    optuna.create_study(study_name="other", storage=f"sqlite:///{db}")
    return db


@pytest.fixture
def workdir(tmp_path: Path, storage_db: Path) -> Path:
    """A base config, a storage holding another study, an earlier report and bench JSON, a
    checkpoint, and files that are no config: what the rows must leave as they are."""
    import shutil

    base = yaml.safe_load((ROOT / "configs" / "apolloscape_grip_pp.yaml").read_text())
    base["data"]["data_dir"] = str(tmp_path / "data")
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    (tmp_path / "blob.bin").write_bytes(bytes(range(256)))
    (tmp_path / "broken.yaml").write_text("data:\n  d_close: [1,\n")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "slice.png").write_bytes(b"\x89PNG earlier report")
    (tmp_path / "results.json").write_text('{"rows": []}\n')
    (tmp_path / "model.ckpt").write_bytes(b"weights")
    (tmp_path / "store").mkdir()
    shutil.copy(storage_db, tmp_path / "store" / "optuna.db")
    return tmp_path


def _fill(value: Any, tmp: Path) -> Any:
    if isinstance(value, str):
        return value.replace("{tmp}", str(tmp))
    if isinstance(value, list):
        return [_fill(v, tmp) for v in value]
    if isinstance(value, dict):
        return {k: _fill(v, tmp) for k, v in value.items()}
    return value


@pytest.mark.parametrize("case, sweep_file", ROWS, ids=[c.id for c, _ in ROWS])
def test_bad_sweep_or_bench_input_is_one_line_and_touches_nothing(
        case: Case, sweep_file: Any, workdir: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(workdir)
    path = workdir / "s.yaml"
    if isinstance(sweep_file, bytes):
        path.write_bytes(sweep_file)
    else:
        path.write_text(yaml.safe_dump({**good_sweep(workdir), **_fill(sweep_file or {},
                                                                         workdir)},
                                       sort_keys=False))
    before = snapshot(workdir)
    argv = [a.replace("{tmp}", str(workdir)).replace("{s}", str(path)) for a in case.argv]
    rc, out, err = grip_in_process(argv, capsys)
    check_error(rc, err, case)
    after = snapshot(workdir)
    assert_unchanged(before, after)
    assert sorted(set(after) - set(before)) == [], "a refused command wrote something"
    assert out == "", out  # refused before any trial, part or report line


def test_the_good_sweep_file_of_the_table_loads(workdir: Path) -> None:
    """The rows change one value each of a file that is valid as it is."""
    from grip_lightning.experiments import sweep

    path = workdir / "s.yaml"
    path.write_text(yaml.safe_dump(good_sweep(workdir), sort_keys=False))
    spec = sweep.load_spec(path)
    assert [p.path for p in spec.params] == ["data.d_close", "model.net.init_args.r"]
