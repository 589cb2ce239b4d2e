//! Shipped configs load; broken ones give located messages that name the key.

use super::*;
use crate::geometry::ConvexSet;
use crate::track::Mode;

fn configs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn shipped(rel: &str) -> String {
    std::fs::read_to_string(configs_dir().join(rel)).expect("shipped config readable")
}

fn parse_text(text: &str) -> Result<ConfigFile, ConfigError> {
    parse(&Source {
        name: "test.toml",
        text,
        dir: Some(&configs_dir()),
    })
}

/// Parse, expect an error about `key`, and check the reported line holds `line_has`.
fn expect_error(text: &str, key: &str, line_has: &str) -> ConfigError {
    let err = parse_text(text).expect_err("broken config must be rejected");
    match &err {
        ConfigError::Invalid { key: k, line, .. } => {
            assert_eq!(k, key, "wrong key in: {err}");
            let reported = text.lines().nth(line - 1).unwrap_or("");
            assert!(
                reported.contains(line_has),
                "line {line} `{reported}` should contain `{line_has}`: {err}"
            );
        }
        other => panic!("expected a located error for `{key}`, got {other}"),
    }
    err
}

#[test]
fn every_shipped_config_loads() {
    let mut count = 0;
    for dir in ["vehicles", "cameras", "tracks"] {
        for entry in std::fs::read_dir(configs_dir().join(dir)).unwrap() {
            let path = entry.unwrap().path();
            load(&path).unwrap_or_else(|e| panic!("{e}"));
            count += 1;
        }
    }
    assert!(count >= 9);
    let daemon = load_daemon(&configs_dir().join("flightd.toml")).unwrap();
    assert_eq!(daemon.track.name, "split_s");
    assert_eq!(daemon.mode, Mode::Togt);
    // The shipped file spells out the defaults.
    assert_eq!(daemon.controller.weights, TrackingWeights::default());
}

#[test]
fn bad_tracking_weights_are_rejected_by_name() {
    let text = shipped("flightd.toml").replace("q_contour = 800.0", "q_contour = -1.0");
    expect_error(
        &text,
        "flightd.controller.weights.q_contour",
        "q_contour = -1.0",
    );
    let text = shipped("flightd.toml").replace("q_contour = 800.0", "q_contour = 1e9");
    expect_error(
        &text,
        "flightd.controller.weights.q_contour",
        "q_contour = 1e9",
    );
    let text = shipped("flightd.toml").replace("catch_up_s = 0.1", "catch_up_s = 5.0");
    expect_error(
        &text,
        "flightd.controller.weights.catch_up_s",
        "catch_up_s = 5.0",
    );
}

#[test]
fn shipped_vehicles_have_the_published_figures() {
    let cpc = load_vehicle(&configs_dir().join("vehicles/cpc.toml")).unwrap();
    assert!((cpc.thrust_to_weight() - 3.3).abs() < 0.01);
    // CPC's torque rows: tau_x = l (f1 − f2 − f3 + f4), tau_y = l (−f1 − f2 + f3 + f4).
    let a = cpc.allocation();
    let expected = [
        [1.0, 1.0, 1.0, 1.0],
        [0.15, -0.15, -0.15, 0.15],
        [-0.15, -0.15, 0.15, 0.15],
        [0.05, -0.05, 0.05, -0.05],
    ];
    for (r, row) in expected.iter().enumerate() {
        for (c, val) in row.iter().enumerate() {
            assert!((a[(r, c)] - val).abs() < 1e-12);
        }
    }
    let rpg = load_vehicle(&configs_dir().join("vehicles/rpg.toml")).unwrap();
    assert!((rpg.hover_thrusts().unwrap()[0] - 0.7 * 9.80665 / 4.0).abs() < 1e-9);
}

#[test]
fn split_s_has_two_laps_of_square_gates_that_fit_the_vehicle() {
    let track = load_track(&configs_dir().join("tracks/split_s.toml")).unwrap();
    assert_eq!(track.gate_count(), 14);
    let sets = track.traversal_sets(Mode::Togt, 0.2).unwrap();
    assert_eq!(sets.len(), 14);
    let ConvexSet::Prism(p) = &sets[0].set else {
        panic!("square gate is a polygon")
    };
    // 1.45 m opening shrunk by 0.2 m each side: 1.05 m.
    let ys: Vec<f64> = p.vertices.iter().map(|v| v.x).collect();
    let width =
        ys.iter().cloned().fold(f64::MIN, f64::max) - ys.iter().cloned().fold(f64::MAX, f64::min);
    assert!((width - 1.05).abs() < 1e-9);
}

#[test]
fn unknown_key_is_named_with_its_line() {
    let text = shipped("vehicles/rpg.toml").replace("mass = 0.7", "mass = 0.7\nmas = 0.7");
    let err = expect_error(&text, "vehicle.mas", "mas = 0.7");
    assert!(err.to_string().contains("unknown field"));
}

#[test]
fn negative_mass_is_rejected() {
    let text = shipped("vehicles/rpg.toml").replace("mass = 0.7 ", "mass = -0.7 ");
    let err = expect_error(&text, "vehicle.mass", "mass = -0.7");
    assert!(
        err.to_string().contains("within [0.001, 1000.0] kg"),
        "{err}"
    );
}

#[test]
fn zero_inertia_component_is_rejected() {
    let text =
        shipped("vehicles/rpg.toml").replace("[0.0024, 0.0018, 0.0037]", "[0.0024, 0.0, 0.0037]");
    expect_error(&text, "vehicle.inertia[1]", "inertia");
}

#[test]
fn thrust_min_above_max_is_rejected() {
    let text = shipped("vehicles/rpg.toml").replace("thrust_min = 0.0 ", "thrust_min = 9.0 ");
    expect_error(&text, "vehicle.thrust_max", "thrust_max");
}

#[test]
fn vehicle_too_weak_to_hover_is_rejected() {
    let text = shipped("vehicles/rpg.toml").replace("thrust_max = 8.5 ", "thrust_max = 1.0 ");
    let err = expect_error(&text, "vehicle.thrust_max", "thrust_max");
    assert!(err.to_string().contains("cannot hover"));
}

#[test]
fn wrong_type_is_rejected() {
    let text = shipped("vehicles/rpg.toml").replace("mass = 0.7 ", "mass = \"heavy\" ");
    expect_error(&text, "vehicle.mass", "heavy");
}

#[test]
fn non_finite_value_is_rejected() {
    let text =
        shipped("vehicles/rpg.toml").replace("thrust_rate_max = 250.0", "thrust_rate_max = nan");
    expect_error(&text, "vehicle.thrust_rate_max", "nan");
}

#[test]
fn three_rotors_are_rejected() {
    let text = shipped("vehicles/rpg.toml");
    let cut = text.rfind("[[vehicle.rotor]]").unwrap();
    let err = expect_error(&text[..cut], "vehicle.rotor", "[[vehicle.rotor]]");
    assert!(err.to_string().contains("exactly 4"));
}

#[test]
fn bad_torque_sign_is_rejected() {
    let text = shipped("vehicles/rpg.toml").replacen("torque_sign = -1", "torque_sign = 2", 1);
    expect_error(&text, "vehicle.rotor[1].torque_sign", "torque_sign = 2");
}

#[test]
fn missing_key_is_named() {
    let text = shipped("cameras/rpg.toml").replace("fx = 286.0", "");
    let err = parse_text(&text).unwrap_err();
    assert_eq!(err.key(), Some("camera.fx"), "{err}");
}

#[test]
fn principal_point_outside_the_image_is_rejected() {
    let text = shipped("cameras/rpg.toml").replace("cx = 320.0", "cx = 900.0");
    expect_error(&text, "camera.cx", "cx = 900.0");
}

#[test]
fn non_unit_start_attitude_is_rejected() {
    let text = shipped("tracks/split_s.toml").replace(
        "position = [-5.0, 4.5, 1.2]",
        "position = [-5.0, 4.5, 1.2]\nattitude = [1.0, 0.5, 0.0, 0.0]",
    );
    let err = expect_error(&text, "track.start.attitude", "attitude");
    assert!(err.to_string().contains("unit quaternion"));
}

#[test]
fn non_convex_polygon_gate_is_rejected() {
    let text = shipped("tracks/multishape_7g.toml").replace(
        "shape = \"triangle\"\nwidth = 2.4\nheight = 2.4",
        "shape = \"polygon\"\nvertices = [[0.0, 0.0], [2.0, -1.0], [0.5, 0.0], [2.0, 1.0]]",
    );
    let err = expect_error(&text, "track.gate[0].vertices", "vertices");
    assert!(err.to_string().contains("convex"));
}

#[test]
fn size_key_of_another_shape_is_rejected() {
    let text =
        shipped("tracks/split_s.toml").replacen("side = 1.45", "side = 1.45\nradius = 2.0", 1);
    expect_error(&text, "track.gate[0].radius", "radius");
}

#[test]
fn unknown_shape_is_rejected() {
    let text =
        shipped("tracks/split_s.toml").replacen("shape = \"square\"", "shape = \"circle\"", 3);
    let err = expect_error(&text, "track.gate[0].shape", "circle");
    assert!(err.to_string().contains("square"));
}

#[test]
fn zero_waypoint_tolerance_is_rejected() {
    let text = shipped("tracks/cpc_19wp.toml");
    let second = text.match_indices("tolerance = 0.3").nth(1).unwrap().0;
    let text = format!(
        "{}tolerance = 0.0{}",
        &text[..second],
        &text[second + "tolerance = 0.3".len()..]
    );
    expect_error(&text, "track.gate[1].tolerance", "tolerance = 0.0");
}

#[test]
fn bad_daemon_address_and_missing_reference_are_rejected() {
    let text = shipped("flightd.toml").replace("udpin:0.0.0.0:14540", "udp:127.0.0.1");
    expect_error(&text, "flightd.link.address", "udp:127.0.0.1");
    // PX4 SITL's form: listen here, talk there until a peer speaks.
    let text = shipped("flightd.toml")
        .replace("udpin:0.0.0.0:14540", "udpin:0.0.0.0:14580,127.0.0.1:14540");
    assert!(parse_text(&text).is_ok());
    let text = shipped("flightd.toml").replace("udpin:0.0.0.0:14540", "udpout:1.2.3.4:1,5.6.7.8:2");
    expect_error(&text, "flightd.link.address", "5.6.7.8:2");
    let text = shipped("flightd.toml").replace("component_id = 191", "component_id = 192");
    expect_error(
        &text,
        "flightd.ground_station.component_id",
        "component_id = 192",
    );
    let text = shipped("flightd.toml").replace("vehicles/rpg.toml", "vehicles/nope.toml");
    let err = expect_error(&text, "flightd.vehicle", "nope");
    assert!(err.to_string().contains("cannot read"));
}

#[test]
fn daemon_plan_stage_is_read_defaults_to_stage_three_and_nonsense_is_named() {
    let ConfigFile::Daemon(cfg) = parse_text(&shipped("flightd.toml")).unwrap() else {
        panic!("flightd.toml is a daemon config");
    };
    assert_eq!(cfg.stage, crate::spec::Stage::Full);
    let without = shipped("flightd.toml").replace("stage = \"full\"", "");
    let ConfigFile::Daemon(cfg) = parse_text(&without).unwrap() else {
        panic!("still a daemon config");
    };
    assert_eq!(cfg.stage, crate::spec::Stage::Full);
    let poly = shipped("flightd.toml").replace("stage = \"full\"", "stage = \"poly\"");
    let ConfigFile::Daemon(cfg) = parse_text(&poly).unwrap() else {
        panic!("still a daemon config");
    };
    assert_eq!(cfg.stage, crate::spec::Stage::Poly);
    let text = shipped("flightd.toml").replace("stage = \"full\"", "stage = \"three\"");
    let err = expect_error(&text, "flightd.stage", "three");
    assert!(err.to_string().contains("`poly` or `full`"), "{err}");
}

#[test]
fn file_of_no_known_kind_is_rejected() {
    let err = parse_text("[plane]\nwings = 2\n").unwrap_err();
    assert!(matches!(err, ConfigError::Kind { .. }));
    let err = parse_text("[vehicle]\n[camera]\n").unwrap_err();
    assert!(err.to_string().contains("more than one"));
}

#[test]
fn garbage_never_panics() {
    let inputs = [
        "",
        "=",
        "[vehicle",
        "[vehicle]\nmass = ",
        "[track]\ngate = 3",
        "\u{0}\u{1}",
        "[[track.gate]]\nshape=1",
        "[flightd]\nvehicle=[[]]",
    ];
    for text in inputs {
        assert!(parse_text(text).is_err(), "{text:?}");
    }
    // Truncations of a real file at every tenth byte.
    let full = shipped("tracks/multishape_7g.toml");
    for cut in (0..full.len()).step_by(10) {
        if full.is_char_boundary(cut) {
            let _ = parse_text(&full[..cut]);
        }
    }
}

#[test]
fn signing_keys_live_in_owner_only_files_are_not_all_zero_and_ids_are_not_broadcast() {
    use std::os::unix::fs::PermissionsExt;
    let gs = |line: &str| shipped("flightd.toml").replace("signing_key_hex = \"\"", line);
    expect_error(
        &gs(&format!("signing_key_hex = \"{}\"", "0".repeat(64))),
        "flightd.ground_station.signing_key_hex",
        "signing_key_hex",
    );
    let dir = std::env::temp_dir().join(format!("flightd-keyfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key = dir.join("key");
    std::fs::write(&key, format!("{}\n", "ab".repeat(32))).unwrap();
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
    let with_file = gs(&format!("signing_key_file = \"{}\"", key.display()));
    let err = expect_error(
        &with_file,
        "flightd.ground_station.signing_key_file",
        "signing_key_file",
    );
    assert!(err.to_string().contains("chmod 600"), "{err}");
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    let ConfigFile::Daemon(cfg) = parse_text(&with_file).unwrap() else {
        panic!("a daemon config");
    };
    assert_eq!(cfg.ground_station.signing_key_hex, "ab".repeat(32));
    // An inline key in a config file others can read is refused too.
    let inline = dir.join("flightd.toml");
    let text = gs(&format!("signing_key_hex = \"{}\"", "ab".repeat(32)))
        .replace(
            "\"vehicles/",
            &format!("\"{}/vehicles/", configs_dir().display()),
        )
        .replace(
            "\"cameras/",
            &format!("\"{}/cameras/", configs_dir().display()),
        )
        .replace(
            "\"tracks/",
            &format!("\"{}/tracks/", configs_dir().display()),
        );
    std::fs::write(&inline, text).unwrap();
    std::fs::set_permissions(&inline, std::fs::Permissions::from_mode(0o644)).unwrap();
    let err = load_daemon(&inline).expect_err("readable by others");
    assert!(err.to_string().contains("mode 644"), "{err}");
    std::fs::set_permissions(&inline, std::fs::Permissions::from_mode(0o600)).unwrap();
    load_daemon(&inline).expect("owner-only");
    let _ = std::fs::remove_dir_all(&dir);
    let text = shipped("flightd.toml").replace("system_id = 1", "system_id = 0");
    expect_error(&text, "flightd.link.system_id", "system_id = 0");
}

#[test]
fn fixed_length_arrays_take_exactly_their_length_whatever_follows() {
    let vehicle = shipped("vehicles/rpg.toml");
    for (from, to) in [
        (
            "inertia = [0.0024, 0.0018, 0.0037]",
            "inertia = [0.0024, 0.0018, 0.0037, 1.0]",
        ),
        (
            "inertia = [0.0024, 0.0018, 0.0037]",
            "inertia = [0.0024, 0.0018]",
        ),
    ] {
        assert!(vehicle.contains(from));
        let err = parse_text(&vehicle.replace(from, to)).expect_err(to);
        let text = err.to_string();
        assert!(
            text.contains("exactly 3 numbers") && text.contains(":13:"),
            "{text}"
        );
    }
    let track = shipped("tracks/split_s.toml");
    for (from, to, n) in [
        (
            "position = [-5.0, 4.5, 1.2]",
            "position = [-5.0, 4.5, \"x\"]",
            3,
        ),
        (
            "position = [-5.0, 4.5, 1.2]",
            "position = [-5.0, 4.5, 1.2, \"x\"]",
            3,
        ),
        (
            "rpy_deg = [0.0, 0.0, 0.0]",
            "rpy_deg = [0.0, 0.0, 0.0, 0.0]",
            3,
        ),
    ] {
        let err = parse_text(&track.replacen(from, to, 1)).expect_err(to);
        let text = err.to_string();
        assert!(
            text.contains(&format!("exactly {n} numbers")) || text.contains("invalid type"),
            "{to}: {text}"
        );
    }
    let polygon = shipped("tracks/multishape_7g.toml").replace(
        "shape = \"triangle\"\nwidth = 2.4\nheight = 2.4",
        "shape = \"polygon\"\nvertices = [[0.0, 1.0], [-1.0, -1.0], [1.0, -1.0, 5.0]]",
    );
    let err = parse_text(&polygon).expect_err("a vertex of 3 numbers");
    assert!(err.to_string().contains("exactly 2 numbers"), "{err}");
    assert!(parse_text(&polygon.replace(", 5.0]", "]")).is_ok());
}

#[test]
fn huge_and_tiny_values_are_refused_by_key_with_readable_numbers() {
    let vehicle = shipped("vehicles/rpg.toml");
    for (from, to, key) in [
        ("mass = 0.7 ", "mass = 1e-300 ", "vehicle.mass"),
        (
            "inertia = [0.0024, 0.0018, 0.0037]",
            "inertia = [1e300, 0.0018, 0.0037]",
            "vehicle.inertia[0]",
        ),
        (
            "thrust_max = 8.5 ",
            "thrust_max = 1e300 ",
            "vehicle.thrust_max",
        ),
    ] {
        assert!(vehicle.contains(from), "{from}");
        let err = expect_error(
            &vehicle.replace(from, to),
            key,
            to.split(' ').next().unwrap(),
        );
        let text = err.to_string();
        assert!(text.contains("plausible") && text.len() < 300, "{text}");
        assert!(
            !text.contains("000000000000"),
            "numbers print short: {text}"
        );
    }
    let track = shipped("tracks/split_s.toml");
    let err = expect_error(
        &track.replacen(
            "position = [-5.0, 4.5, 1.2]",
            "position = [-5.0, 1e300, 1.2]",
            1,
        ),
        "track.start.position[1]",
        "1e300",
    );
    assert!(err.to_string().contains("1e300"), "{err}");
}

#[test]
fn a_start_or_gate_below_the_ground_is_named() {
    let track = shipped("tracks/split_s.toml");
    let err = expect_error(
        &track.replacen(
            "position = [-5.0, 4.5, 1.2]",
            "position = [-5.0, 4.5, -1.0]",
            1,
        ),
        "track.start.position[2]",
        "-1.0",
    );
    assert!(err.to_string().contains("below the ground"), "{err}");
    expect_error(
        &track.replacen(
            "position = [-1.1, -1.6, 3.6]",
            "position = [-1.1, -1.6, -0.5]",
            1,
        ),
        "track.gate[0].position[2]",
        "-0.5",
    );
}

#[test]
fn names_with_control_characters_are_refused() {
    let vehicle = shipped("vehicles/rpg.toml");
    let line = vehicle.lines().find(|l| l.starts_with("name = ")).unwrap();
    let err = expect_error(
        &vehicle.replace(line, "name = \"rpg\\u001b[31m\""),
        "vehicle.name",
        "name",
    );
    assert!(err.to_string().contains("control characters"), "{err}");
}

#[test]
fn tunnels_take_at_most_the_midpoints_that_plan() {
    let text = shipped("tracks/multishape_7g.toml");
    let gate = "shape = \"triangle\"\nwidth = 2.4\nheight = 2.4";
    assert!(text.contains(gate));
    let with = |m: usize| text.replace(gate, &format!("{gate}\nlength = 3.0\nmidpoints = {m}"));
    assert!(parse_text(&with(super::track_file::MAX_TUNNEL_MIDPOINTS)).is_ok());
    let err = expect_error(&with(15), "track.gate[0].midpoints", "midpoints = 15");
    assert!(err.to_string().contains("at most 14"), "{err}");
}

#[test]
fn the_worker_niceness_and_pinned_cpus_are_read_and_nonsense_is_named() {
    let ConfigFile::Daemon(cfg) = parse_text(&shipped("flightd.toml")).unwrap() else {
        panic!("flightd.toml is a daemon config");
    };
    assert_eq!(cfg.planner.nice, 10);
    assert!(cfg.planner.cpus.is_empty() && cfg.controller.cpus.is_empty());
    let pinned = shipped("flightd.toml").replace("nice = 10", "nice = 15\ncpus = [0, 1, 2]");
    let ConfigFile::Daemon(cfg) = parse_text(&pinned).unwrap() else {
        panic!("still a daemon config");
    };
    assert_eq!((cfg.planner.nice, cfg.planner.cpus), (15, vec![0, 1, 2]));
    let text = shipped("flightd.toml").replace("nice = 10", "nice = 25");
    let err = expect_error(&text, "flightd.planner.nice", "nice = 25");
    assert!(err.to_string().contains("between 0 and 19"), "{err}");
    let text = shipped("flightd.toml").replace("nice = 10", "cpus = [1, 1]");
    let err = expect_error(&text, "flightd.planner.cpus", "cpus = [1, 1]");
    assert!(err.to_string().contains("twice"), "{err}");
    let text = shipped("flightd.toml").replace("priority = 80", "priority = 80\ncpus = [5000]");
    expect_error(&text, "flightd.controller.cpus", "cpus = [5000]");
}
