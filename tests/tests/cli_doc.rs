//! docs/cli.md is the command-line reference generated from the clap definitions: every
//! binary's `--help`, and every subcommand's, as the binaries print them. This test
//! regenerates it and fails when the checked-in file differs (`UPDATE_DOCS=1` rewrites it).

use std::process::Command;
use tests::{binary, workspace};

/// The subcommands listed under "Commands:" in a help text (without `help`).
fn subcommands(help: &str) -> Vec<String> {
    let Some(start) = help.find("\nCommands:\n") else {
        return Vec::new();
    };
    help[start + 11..]
        .lines()
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| *name != "help")
        .map(str::to_string)
        .collect()
}

/// `path`'s help and, depth first, its subcommands', as markdown sections.
fn render(cmd: &dyn Fn() -> Command, shown: &str, path: &[String], out: &mut String) {
    let output = cmd()
        .args(path)
        .arg("--help")
        .output()
        .expect("the binary runs");
    assert!(output.status.success(), "{shown} {path:?} --help failed");
    let help = String::from_utf8(output.stdout).expect("UTF-8 help");
    let title = std::iter::once(shown.to_string())
        .chain(path.iter().cloned())
        .collect::<Vec<_>>()
        .join(" ");
    out.push_str(&format!(
        "\n## `{title}`\n\n```text\n{}\n```\n",
        help.trim_end()
    ));
    for sub in subcommands(&help) {
        let mut deeper = path.to_vec();
        deeper.push(sub);
        render(cmd, shown, &deeper, out);
    }
}

#[test]
fn cli_md_is_the_clap_definitions_of_every_binary() {
    let mut doc = String::from(
        "# Command-line reference\n\n\
         Generated from the binaries' clap definitions by `tests/tests/cli_doc.rs` (CI checks\n\
         that it matches; `UPDATE_DOCS=1 cargo test --release -p tests --test cli_doc`\n\
         rewrites it). `flightd` runs the lab's commands (`plan`, `fly`, `sim`, `evaluate`,\n\
         `bench`, `track`, `vehicle`) with `flightd-lab` beside it. What the commands print\n\
         and the figures behind their defaults: [features.md](features.md) and\n\
         [results.md](results.md); the configuration: [config.md](config.md).\n",
    );
    let binaries = [
        ("flightd", "flightd", "flightd"),
        ("flightd-lab", "flightd-lab", "flightd"),
        ("controller", "controller", "controller"),
        ("planner-worker", "planner-worker", "planner-worker"),
        ("sim", "sim", "sim"),
    ];
    for (package, bin, shown) in binaries {
        let make = || binary(package, bin);
        if bin == "flightd-lab" {
            // The lab's commands, as `flightd <command>` shows them (its own top-level
            // help repeats flightd's list).
            let output = make().arg("--help").output().expect("flightd-lab runs");
            let help = String::from_utf8(output.stdout).expect("UTF-8 help");
            for sub in subcommands(&help) {
                render(&make, shown, &[sub], &mut doc);
            }
        } else {
            render(&make, shown, &[], &mut doc);
        }
    }
    let path = workspace().join("docs/cli.md");
    if std::env::var_os("UPDATE_DOCS").is_some() {
        std::fs::write(&path, &doc).expect("docs/cli.md is writable");
        return;
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        checked_in == doc,
        "docs/cli.md does not match the clap definitions: regenerate it with \
         `UPDATE_DOCS=1 cargo test --release -p tests --test cli_doc`"
    );
}
