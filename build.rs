//! Bakes the MuJoCo library folder into the binaries' rpath so `subgoal` and the tests find
//! `libmujoco.so` without LD_LIBRARY_PATH. The folder comes from MUJOCO_DYNAMIC_LINK_DIR
//! (set in .cargo/config.toml to .deps/mujoco/lib, which tools/setup fills).
fn main() {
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
