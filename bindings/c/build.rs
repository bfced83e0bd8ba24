//! Generates the C header from `src/` with cbindgen into `$OUT_DIR/occlude.h`; the
//! `header` test checks it against the committed `include/occlude.h`. The version
//! macros come from the crate version, so a version bump shows up as a header change.

use std::path::PathBuf;

fn main() {
    let crate_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("occlude.h");
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    let mut config =
        cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("bindings/c/cbindgen.toml parses");
    let v = |k: &str| std::env::var(k).expect("cargo sets the version variables");
    let version = format!(
        "\n/* Version of this header (compare with occlude_version() at run time; while the\n   major version is 0, only the same minor version is ABI-compatible). */\n\
         #define OCCLUDE_VERSION_MAJOR {}\n#define OCCLUDE_VERSION_MINOR {}\n#define OCCLUDE_VERSION_PATCH {}\n\
         #define OCCLUDE_VERSION_STRING \"{}\"\n",
        v("CARGO_PKG_VERSION_MAJOR"),
        v("CARGO_PKG_VERSION_MINOR"),
        v("CARGO_PKG_VERSION_PATCH"),
        v("CARGO_PKG_VERSION"),
    );
    config.after_includes = Some(format!("{}{version}", config.after_includes.take().unwrap_or_default()));
    cbindgen::Builder::new()
        .with_crate(&crate_dir)
        .with_config(config)
        .generate()
        .expect("cbindgen generates the header")
        .write_to_file(out);
}
