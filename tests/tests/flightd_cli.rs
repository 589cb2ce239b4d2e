//! `flightd check` and `flightd track import` as a user runs them.

use tests::{binary, config, reference};

fn flightd(args: &[&str]) -> (i32, String, String) {
    let out = binary("flightd", "flightd")
        .args(args)
        .output()
        .expect("flightd runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn check_prints_one_line_per_shipped_config() {
    let mut files: Vec<String> = Vec::new();
    for dir in ["vehicles", "cameras", "tracks"] {
        for e in std::fs::read_dir(config(dir)).unwrap() {
            files.push(e.unwrap().path().display().to_string());
        }
    }
    files.push(config("flightd.toml").display().to_string());
    let args: Vec<&str> = std::iter::once("check")
        .chain(files.iter().map(String::as_str))
        .collect();
    let (code, stdout, stderr) = flightd(&args);
    assert_eq!(code, 0, "{stderr}");
    assert_eq!(stdout.lines().count(), files.len(), "{stdout}");
    assert!(stdout.contains("thrust-to-weight 4.95"), "{stdout}");
    assert!(stdout.contains("14 gates (7 per lap x 2 laps)"), "{stdout}");
}

#[test]
fn check_of_a_broken_file_exits_2_naming_key_and_line() {
    let dir = std::env::temp_dir().join(format!("flightd-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(config("vehicles/rpg.toml"))
        .unwrap()
        .replace("thrust_max = 8.5 ", "thrust_max = -8.5 ");
    let line = text
        .lines()
        .position(|l| l.starts_with("thrust_max"))
        .unwrap()
        + 1;
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text).unwrap();
    let (code, _, stderr) = flightd(&[
        "check",
        bad.to_str().unwrap(),
        config("cameras/rpg.toml").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(stderr.contains(&format!("bad.toml:{line}:")), "{stderr}");
    assert!(stderr.contains("`vehicle.thrust_max`"), "{stderr}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn imported_peer_track_passes_check() {
    let Some(yaml) = reference("togt_planner/race_uzh_7g_multiprisma.yaml") else {
        eprintln!("skipped: shared/reference is not beside this checkout");
        return;
    };
    let (code, toml, stderr) = flightd(&["track", "import", yaml.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    let dir = std::env::temp_dir().join(format!("flightd-import-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("imported.toml");
    std::fs::write(&out, toml).unwrap();
    let (code, stdout, stderr) = flightd(&["check", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("7 gates"), "{stdout}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn import_of_a_non_peer_file_exits_2() {
    let (code, _, stderr) = flightd(&[
        "track",
        "import",
        config("vehicles/rpg.toml").to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(stderr.contains("error:"), "{stderr}");
}

/// Absurd flags are refused before any work, naming the flag; a flight that crashes fails
/// the command (exit 3, as `flightd sim`), with its report still printed.
#[test]
fn absurd_flags_are_refused_and_a_crashed_fly_exits_3() {
    let (track, vehicle) = (config("tracks/split_s.toml"), config("vehicles/rpg.toml"));
    let plan = |extra: &[&str]| -> Vec<String> {
        ["plan", "--track", &track.display().to_string(), "--vehicle"]
            .iter()
            .map(|s| s.to_string())
            .chain([vehicle.display().to_string()])
            .chain(extra.iter().map(|s| s.to_string()))
            .collect()
    };
    for (args, flag) in [
        (
            ["fly", "--lockstep", "--q-contour", "1e9"]
                .map(String::from)
                .to_vec(),
            "--q-contour",
        ),
        (plan(&["--dt", "0.000001"]), "--dt"),
        (
            plan(&["--warm-start-heading", "NaN"]),
            "--warm-start-heading",
        ),
        (plan(&["--warm-start-heading=-1"]), "--warm-start-heading"),
    ] {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let args = &args[..];
        let (code, _, stderr) = flightd(args);
        assert_ne!(code, 0, "{args:?} accepted");
        assert!(
            stderr.contains(flag) && stderr.contains("within"),
            "{args:?}: {stderr}"
        );
    }
    // Tracking weights far too weak (but in range) let the vehicle drift into g4's frame.
    let (code, stdout, stderr) = flightd(&[
        "fly",
        "--lockstep",
        "--ideal",
        "--stage",
        "poly",
        "--q-contour",
        "1e-6",
        "--q-lag",
        "1e-6",
        "--json",
    ]);
    assert_eq!(code, 3, "{stdout}{stderr}");
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).expect("the report");
    assert_eq!(report["crashed"], true, "{report}");
}
