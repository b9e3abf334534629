//! WGSL sources, one file (or generated text, `shadergen`) per kernel family, each with
//! `shaders/common.wgsl` prepended.

use super::shadergen;
use std::sync::OnceLock;

macro_rules! shader {
    ($file:literal) => {
        concat!(
            include_str!("../../shaders/common.wgsl"),
            "\n",
            include_str!(concat!("../../shaders/", $file))
        )
    };
}

/// The source of a shader family by name (`elementwise`, `matmul`, ...).
pub fn shader_source(name: &str) -> Option<&'static str> {
    Some(match name {
        "elementwise" => shader!("elementwise.wgsl"),
        "reduce" => shader!("reduce.wgsl"),
        "matmul" => shader!("matmul.wgsl"),
        "shape" => shader!("shape.wgsl"),
        "softmax" => shader!("softmax.wgsl"),
        "layernorm" => shader!("layernorm.wgsl"),
        "embedding" => shader!("embedding.wgsl"),
        "optim" => shader!("optim.wgsl"),
        "vq" => shader!("vq.wgsl"),
        "sample" => shader!("sample.wgsl"),
        "ppo" => shader!("ppo.wgsl"),
        _ => return generated_source(name),
    })
}

/// A generated family's text with the prelude, made once per process.
fn generated_source(name: &str) -> Option<&'static str> {
    static TEXT: [OnceLock<String>; shadergen::GENERATED_SHADERS.len()] =
        [const { OnceLock::new() }; shadergen::GENERATED_SHADERS.len()];
    let i = shadergen::GENERATED_SHADERS
        .iter()
        .position(|s| *s == name)?;
    Some(TEXT[i].get_or_init(|| {
        let body = shadergen::generate(name).expect("every GENERATED_SHADERS entry generates");
        format!("{}\n{body}", include_str!("../../shaders/common.wgsl"))
    }))
}

/// Every shader family, for `marie-gpu info --shaders` and the shader validation test.
/// (`matmul_sw`, `matmul_sw_us` and `attention_sg` use subgroup operations: they validate only where the
/// SUBGROUP feature is on.)
pub const SHADERS: &[&str] = &[
    "elementwise",
    "reduce",
    "matmul",
    "matmul_sw",
    "matmul_sw_us",
    "matmul_swu",
    "shape",
    "softmax",
    "layernorm",
    "embedding",
    "optim",
    "vq",
    "sample",
    "ppo",
    "attention",
    "attention_sg",
    "decode",
];
