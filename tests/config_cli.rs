use crate::util::{hvacrl, stderr, stdout, Scratch};

#[test]
fn show_prints_a_config_that_checks_clean() {
    let s = Scratch::new("show");
    let out = hvacrl(&s.0, &["config", "show"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("[dqn]") && text.contains("gamma = 0.95"),
        "{text}"
    );
    let file = s.write("shown.toml", &text);
    let out = hvacrl(&s.0, &["config", "check", file.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("ok"));
}

#[test]
fn check_rejects_bad_files_naming_the_problem() {
    let s = Scratch::new("check");
    let cases = [
        (
            "unknown.toml",
            "[dqn]\nlearning_rat = 0.1\n",
            &["dqn", "learning_rat"][..],
        ),
        ("section.toml", "[dqm]\ngamma = 0.9\n", &["dqm"][..]),
        (
            "type.toml",
            "[reward]\nlambda_p = \"high\"\n",
            &["reward.lambda_p", "high"][..],
        ),
        (
            "range.toml",
            "[comfort]\nrelative_humidity_pct = 140\n",
            &["comfort.relative_humidity_pct", "140", "[0, 100]"][..],
        ),
        (
            "length.toml",
            "[zones]\nbeta = [1.0, 1.0]\n",
            &["zones.beta", "length"][..],
        ),
        (
            "syntax.toml",
            "[episodes\nstart_minute = 1\n",
            &["not valid TOML"][..],
        ),
        (
            "date.toml",
            "[episodes]\nheldout_days = [\"2021-8-12\"]\n",
            &["episodes.heldout_days[0]", "YYYY-MM-DD"][..],
        ),
    ];
    for (name, text, needles) in cases {
        let file = s.write(name, text);
        let out = hvacrl(&s.0, &["config", "check", file.to_str().unwrap()]);
        assert!(!out.status.success(), "{name} must fail");
        let err = stderr(&out);
        for n in needles {
            assert!(err.contains(n), "{name}: message {err:?} lacks {n:?}");
        }
        assert!(err.contains(name), "{name}: message names the file: {err}");
    }
    let out = hvacrl(&s.0, &["config", "check", "missing.toml"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("missing.toml"));
}

#[test]
fn a_partial_file_overrides_only_its_keys() {
    let s = Scratch::new("partial");
    let file = s.write("mine.toml", "[reward]\nlambda_p = 2.5\n");
    let out = hvacrl(
        &s.0,
        &["--config", file.to_str().unwrap(), "config", "show"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("lambda_p = 2.5"), "{text}");
    assert!(text.contains("gamma = 0.95"), "{text}");
}

#[test]
fn task_presets_are_chosen_by_flag_or_key_and_checked() {
    let s = Scratch::new("task");
    let out = hvacrl(&s.0, &["--task-preset", "paper", "config", "show"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("energy = \"fans\"") && text.contains("lambda_p = 50.0"),
        "{text}"
    );
    let out = hvacrl(&s.0, &["config", "show"]);
    let text = stdout(&out);
    assert!(
        text.contains("energy = \"hvac\"") && text.contains("preset = \"hvac\""),
        "{text}"
    );
    let out = hvacrl(&s.0, &["--task-preset", "cheap", "config", "show"]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("task.preset") && err.contains("cheap") && err.contains("paper"),
        "{err}"
    );
}
