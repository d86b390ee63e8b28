//! Embeds the bundled default model (`models/default.safetensors`) into the binary, so the
//! predictor runs on its built-in defaults from anywhere. Without the file the embedded model is
//! empty and the service says how to train one.

fn main() {
    let src = std::path::Path::new("models/default.safetensors");
    println!("cargo:rerun-if-changed=models/default.safetensors");
    println!("cargo:rerun-if-changed=models");
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("default_model.bin");
    let bytes = std::fs::read(src).unwrap_or_default();
    std::fs::write(out, bytes).unwrap();
}
