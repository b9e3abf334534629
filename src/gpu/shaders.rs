//! WGSL sources, one file per kernel family, each with `shaders/common.wgsl` prepended.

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
        "matmul_sw" => shader!("matmul_sw.wgsl"),
        "matmul_sw_us" => shader!("matmul_sw_us.wgsl"),
        "matmul_swu" => shader!("matmul_swu.wgsl"),
        "shape" => shader!("shape.wgsl"),
        "softmax" => shader!("softmax.wgsl"),
        "layernorm" => shader!("layernorm.wgsl"),
        "embedding" => shader!("embedding.wgsl"),
        "optim" => shader!("optim.wgsl"),
        "vq" => shader!("vq.wgsl"),
        "sample" => shader!("sample.wgsl"),
        "ppo" => shader!("ppo.wgsl"),
        "attention" => shader!("attention.wgsl"),
        "attention_sg" => shader!("attention_sg.wgsl"),
        "decode" => shader!("decode.wgsl"),
        _ => return None,
    })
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
