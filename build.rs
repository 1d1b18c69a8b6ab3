//! Bakes the MuJoCo library folder into the binaries' rpath so `subgoal` and the tests find
//! `libmujoco.so` without LD_LIBRARY_PATH. The folder comes from MUJOCO_DYNAMIC_LINK_DIR
//! (set in .cargo/config.toml to .deps/mujoco/lib, which tools/setup fills).
fn main() {
    git_commit();
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::path::Path::new(&dir);
        if !dir.join("libmujoco.so").exists() {
            println!(
                "cargo::warning=MuJoCo library not found in {}: run tools/setup (extracts it from the mujoco==3.17.0 wheel)",
                dir.display()
            );
        }
        println!("cargo::rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}

/// `SUBGOAL_GIT_COMMIT`: the commit being built (run folders record it, `train::run_record`);
/// empty outside a git checkout. Rebuilt when HEAD moves.
fn git_commit() {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_default();
    println!("cargo::rustc-env=SUBGOAL_GIT_COMMIT={commit}");
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        println!("cargo::rerun-if-changed={dir}/HEAD");
        if let Some(head_ref) = git(&["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo::rerun-if-changed={dir}/{head_ref}");
        }
        println!("cargo::rerun-if-changed={dir}/packed-refs");
    }
}
