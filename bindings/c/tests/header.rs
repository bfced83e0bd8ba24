//! The committed header must equal what cbindgen generates from the current source.
//! Regenerate it with `OCCLUDE_UPDATE_HEADER=1 cargo test -p occlude-c --test header`.

#[test]
fn committed_header_matches_cbindgen() {
    let generated = include_str!(concat!(env!("OUT_DIR"), "/occlude.h"));
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/include/occlude.h");
    if std::env::var_os("OCCLUDE_UPDATE_HEADER").is_some() {
        std::fs::write(path, generated).expect("write include/occlude.h");
    }
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        committed == generated,
        "bindings/c/include/occlude.h is out of date; run OCCLUDE_UPDATE_HEADER=1 cargo test -p occlude-c --test header"
    );
}
