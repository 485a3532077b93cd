//! Gives the `pnp` binary an rpath to torch's library folder, so it runs without
//! `LD_LIBRARY_PATH` once built. The folder comes from the same Python that tch's build uses
//! (`LIBTORCH_USE_PYTORCH=1`): `$PNP_PYTHON`, else `python3` on the path.

use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=PNP_PYTHON");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let python = std::env::var("PNP_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python)
        .args(["-c", "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))"])
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let dir = String::from_utf8_lossy(&o.stdout).trim().to_string();
            println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{dir}");
        }
        // Without torch the link fails anyway, with torch-sys's own message.
        _ => println!("cargo:warning=could not ask {python} where torch's libraries are; `pnp` will need LD_LIBRARY_PATH"),
    }
}
