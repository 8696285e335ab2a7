"""One deployment file: `--profile FILE` (TOML or JSON5) holds the flags' settings, flags override
it, `opal config show` prints the result, and `opal up --profile` starts what the file says."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import build_parser
from services.runtime.launch import free_port
from services.runtime.profile import ProfileError, apply_profile, read_profile

ROOT = Path(__file__).resolve().parents[1]


def opal(*argv: str, env=None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_toml_and_json5_profiles_flatten_their_tables_and_take_either_spelling(tmp_path):
    (tmp_path / "lab.toml").write_text('ns = "lab"\nservices = ["nlu", "grounding"]\n[trainer]\n'
                                       'train-schedule = "barrier"\ntrain_min_labels = 8\n')
    assert read_profile(tmp_path / "lab.toml") == {"ns": "lab", "services": ["nlu", "grounding"],
                                                   "train_schedule": "barrier", "train_min_labels": 8}
    (tmp_path / "lab.json5").write_text('{\n  // comments and trailing commas\n  ns: "lab5",\n'
                                        '  recorder: {log_max_mb: 256,},\n}\n')
    assert read_profile(tmp_path / "lab.json5") == {"ns": "lab5", "log_max_mb": 256}


@pytest.mark.parametrize("text, says", [
    ("world = \n", "not TOML: Invalid value (at line 1"),
    ('[a]\n[a.b]\nc = 1\n', "tables group settings one level deep only"),
    ('wrold = "emoji"\n', "no option 'wrold' (did you mean world?)"),
])
def test_a_bad_profile_is_refused_naming_the_file(tmp_path, text, says):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as refused:
        apply_profile(build_parser(), ["up"], str(path))
    assert str(path) in str(refused.value) and says in str(refused.value)
    done = opal("config", "show", "--profile", str(path))
    assert done.returncode == 2 and says in done.stderr


def test_flags_override_the_profile_and_lists_fill_options_of_several_values(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text('world = "emoji"\nn_objects = 400\nextractor = "handcrafted"\nbatches = [1, 2, 3]\n'
                    'services = ["nlu", "grounding"]\n')
    shown = opal("config", "show", "--profile", str(path), "--n-objects", "200", "--json")
    assert shown.returncode == 0, shown.stderr
    values = json.loads(shown.stdout)
    assert (values["world"], values["n_objects"], values["extractor"]) == ("emoji", 200, "handcrafted")
    assert values["services"] == ["nlu", "grounding"] and values["train_schedule"] == "continuous"  # a default
    parser = build_parser()
    argv = ["experiment", "oal-policy", "--profile", str(path)]
    apply_profile(parser, argv, str(path))
    args = parser.parse_args(argv)
    assert args.batches == [1, 2, 3] and args.world == "emoji"  # the keys `opal up` would ignore, it takes
    bad = tmp_path / "bad.toml"
    bad.write_text('world = "photos"\n')  # checked like the flag
    done = opal("config", "show", "--profile", str(bad))
    assert done.returncode == 2 and "expected tabletop, emoji, images:DIR" in done.stderr


def test_opal_up_starts_what_the_profile_says(tmp_path):
    ns = f"prof{os.getpid()}"
    path = tmp_path / "deploy.toml"
    path.write_text(f'ns = "{ns}"\nendpoint = "tcp/127.0.0.1:{free_port()}"\nrun_dir = "{tmp_path / "run"}"\n'
                    f'cache_dir = "{tmp_path / "cache"}"\nn_objects = 200\nextractor = "handcrafted"\n'
                    f'skills = "objects"\nservices = ["recorder", "nlu", "grounding"]\n'
                    f'[recorder]\nlog_max_mb = 32\n')
    env = {**os.environ, "OPAL_HOME": str(tmp_path / "home")}
    try:
        up = opal("up", "--profile", str(path), "--timeout", "200", env=env, timeout=320)
        assert up.returncode == 0, up.stderr[-2000:]
        (deployment,) = json.loads(opal("ls", "--json", env=env).stdout)["deployments"]
        assert deployment["ns"] == ns and sorted(deployment["services"]) == ["grounding", "nlu", "recorder"]
        argv = json.loads((tmp_path / "home" / "supervisors" / f"{ns}.json").read_text())["settings"]
        given = dict(zip(argv[::2], argv[1::2]))  # what the supervisor hands every service
        assert given["--log-max-mb"] == "32.0" and given["--run-dir"] == str(tmp_path / "run")
        assert given["--skills"] == "objects" and given["--n-objects"] == "200"
    finally:
        opal("down", "--ns", ns, env=env)


def test_the_office_file_format_has_a_json_schema_that_agrees_with_the_loader(tmp_path):
    """docs/commands.md's `--office FILE` format: the built-in building validates; what the loader
    refuses, the schema refuses too."""
    import jsonschema

    from services.worlds.office import DEFAULT_PATH, OfficeError, OfficeWorld
    schema = json.loads((ROOT / "schemas" / "office.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    building = json.loads(DEFAULT_PATH.read_text())
    assert list(validator.iter_errors(building)) == []
    broken = [{**building, "rooms": []}, {**building, "items": [{"id": "Coffee", "names": ["coffee"]}]},
              {**building, "people": [{"id": "zed", "first": "Zed"}]}, {k: v for k, v in building.items() if k != "items"},
              {**building, "rooms": [{"id": "lab", "names": []}]}]
    for n, data in enumerate(broken):
        path = tmp_path / f"office{n}.json"
        path.write_text(json.dumps(data))
        assert list(validator.iter_errors(data)), data
        with pytest.raises(OfficeError, match=str(path)):
            OfficeWorld.load(path)
