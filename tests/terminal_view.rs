//! `calflow run` on a terminal (tmux, 170×50): the status view owns the screen. Its redraws
//! leave no fragments of earlier blocks, no log line lands among them (logs go to the run's
//! log files, read with `calflow logs`), and the final summary is printed whole after the
//! last redraw.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::*;

/// A tmux server of this test's own, stopped when dropped.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn start(socket: &str, command: &str) -> Self {
        let installed = Command::new("tmux").arg("-V").output();
        assert!(
            installed.is_ok_and(|o| o.status.success()),
            "this test needs tmux: `apt-get install -y tmux` (scripts/test.sh installs it)"
        );
        let tmux = Tmux {
            socket: socket.to_string(),
        };
        let status = Command::new("tmux")
            .args([
                "-L",
                socket,
                "-f",
                "/dev/null",
                "new-session",
                "-d",
                "-x",
                "170",
                "-y",
                "50",
            ])
            .arg(command)
            .status()
            .expect("tmux");
        assert!(status.success(), "tmux new-session");
        tmux
    }

    fn screen(&self) -> String {
        let out = Command::new("tmux")
            .args(["-L", &self.socket, "capture-pane", "-p"])
            .output()
            .expect("tmux capture-pane");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .status();
    }
}

#[test]
fn the_view_redraws_cleanly_and_ends_with_the_whole_summary() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let name = unique_name("tmux");
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo.toml");
    let state = dir.join("state");
    let command = format!(
        "cd {dir} && XDG_STATE_HOME={state} {CALFLOW} run {demo} --name {name} \
         --status-every 0.2 --set source.speed=10; echo $? > exit-code; sleep 600",
        dir = dir.display(),
        state = state.display(),
        demo = demo.display(),
    );
    let tmux = Tmux::start(&name, &command);
    let exit = dir.join("exit-code");
    assert!(
        eventually(Duration::from_secs(90), || exit.exists()),
        "the run ends; screen:\n{}",
        tmux.screen()
    );
    let screen = tmux.screen();
    assert_eq!(
        std::fs::read_to_string(&exit).unwrap().trim(),
        "0",
        "{screen}"
    );
    let lines: Vec<&str> = screen.lines().collect();
    let headers = lines.iter().filter(|l| l.starts_with("stage ")).count();
    assert_eq!(headers, 1, "one block on screen, no fragments:\n{screen}");
    for bad in ["INFO", "WARN", "poorly determined"] {
        assert!(
            !screen.contains(bad),
            "no log line `{bad}` on screen:\n{screen}"
        );
    }
    // The block, then the summary after it, whole.
    let header = lines.iter().position(|l| l.starts_with("stage ")).unwrap();
    let summary = lines
        .iter()
        .position(|l| l.starts_with("model quadratic:"))
        .unwrap_or_else(|| panic!("the summary:\n{screen}"));
    assert!(summary > header, "{screen}");
    for stage in ["source", "segment", "integrate", "rls", "correct"] {
        let row = lines[header..summary]
            .iter()
            .find(|l| l.starts_with(stage))
            .unwrap_or_else(|| panic!("{stage} in the block:\n{screen}"));
        assert!(row.contains(" finished "), "{row}");
    }
    let mut at = summary;
    for name in [
        "T_xx", "T_xy", "T_xz", "T_yx", "T_yy", "T_yz", "T_zx", "T_zy", "T_zz", "S_xx", "S_yy",
        "S_zz", "b_x", "b_y", "b_z",
    ] {
        at += 1;
        assert!(
            lines[at].trim_start().starts_with(name) && lines[at].contains(" ± "),
            "{name} at line {at}:\n{screen}"
        );
    }
    assert!(
        lines[at + 1].starts_with("gravity residual RMS over the rests:"),
        "{screen}"
    );
    assert!(lines[at + 2].starts_with("faces (marked): "), "{screen}");
    assert!(lines[at + 3].starts_with("logs: "), "{screen}");
    // Every line is a line of the block, the summary or the converged line above it.
    for (i, line) in lines.iter().enumerate() {
        if i < header {
            assert!(
                line.is_empty() || line.starts_with("CONVERGED"),
                "before the block: `{line}`:\n{screen}"
            );
        }
    }

    // The logs are kept, per stage.
    let logs = |stage: &str| {
        let out = Command::new(CALFLOW)
            .args(["logs", stage, "--pipeline", &name])
            .env("XDG_STATE_HOME", &state)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    assert!(logs("_launcher").contains("all stages running"));
    assert!(logs("rls").contains("every parameter is determined"));
    drop(tmux);
    assert_clean(&name);
}
