//! The documentation cannot drift from the command line: every `subgoal …` command in a
//! shell code block of README.md and docs/**/*.md parses with the CLI as it is (flags,
//! enumerated values, number ranges), run with SUBGOAL_PARSE_ONLY so nothing executes.

use std::path::{Path, PathBuf};

fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            markdown_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "md") {
            out.push(p);
        }
    }
}

/// The `subgoal` command lines of `text`'s ```sh / ```bash / ```console blocks (a `$ `
/// prompt and trailing comments dropped, `\` continuations joined).
fn commands(text: &str) -> Vec<String> {
    let (mut out, mut in_shell, mut pending) = (Vec::new(), false, String::new());
    for line in text.lines() {
        let t = line.trim();
        if let Some(lang) = t.strip_prefix("```") {
            in_shell = !in_shell && matches!(lang.trim(), "sh" | "bash" | "console" | "shell");
            continue;
        }
        if !in_shell {
            continue;
        }
        let t = t.strip_prefix("$ ").unwrap_or(t);
        let t = match t.find(" #") {
            Some(i) => &t[..i],
            None => t,
        };
        pending.push_str(t.trim_end_matches('\\').trim());
        pending.push(' ');
        if t.ends_with('\\') {
            continue;
        }
        let cmd = std::mem::take(&mut pending);
        let cmd = cmd.trim();
        if cmd.starts_with("subgoal ") {
            out.push(cmd.to_string());
        }
    }
    out
}

/// Splits a shell command line on spaces, keeping quoted words whole.
fn words(cmd: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote) = (Vec::new(), String::new(), None);
    for c in cmd.chars() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, ' ') => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
            _ => cur.push(c),
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

#[test]
fn every_documented_command_parses() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![root.join("README.md")];
    markdown_files(&root.join("docs"), &mut files);
    let mut checked = 0;
    let mut failures = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for cmd in commands(&text) {
            // Shell plumbing after the command (`> file`, `| head`) is not the CLI's.
            let cmd = cmd.split(['>', '|']).next().unwrap().trim().to_string();
            let args = words(&cmd);
            let out = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
                .args(&args[1..])
                .env("SUBGOAL_PARSE_ONLY", "1")
                .output()
                .unwrap();
            checked += 1;
            if !out.status.success() {
                failures.push(format!(
                    "{}: `{cmd}`:\n{}",
                    f.strip_prefix(root).unwrap().display(),
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(checked >= 20, "only {checked} documented commands found");
}

#[test]
fn the_extractor_reads_prompts_comments_and_continuations() {
    let text = "x\n```sh\n$ subgoal train --config a.toml \\\n  --out runs/a   # comment\nls\n```\n\
                ```toml\nsubgoal = 1\n```\n";
    assert_eq!(
        commands(text),
        ["subgoal train --config a.toml --out runs/a"]
    );
    assert_eq!(
        words("subgoal x --s \"a b\" c"),
        ["subgoal", "x", "--s", "a b", "c"]
    );
}
