//! Generated WGSL: the software-adapter matmul kernels (register tiles, one entry point per entry of the
//! kernel table) and the loop-unrolled attention and decode kernels, made from the hand-written templates
//! in `shaders/*.wgsl.in` when a module is first needed (`gpu::shader_source` caches the text; `Gpu` caches
//! the module).
//!
//! One way to make WGSL from a template (`expand`): kernel families (`//#kernel NAME FLAG... KEY=VALUE...`
//! lines over one body, lines tagged `//? FLAG` kept per entry, `instantiate`), then loops bounded by a
//! known count unrolled (`unroll`). What a pipeline sets at creation (transposes, bias, activation, head
//! dim) stays WGSL override constants. One table, `SW_MATMUL_KERNELS`, describes every generated matmul
//! entry point: the generator writes its `//#kernel` lines, `MatmulVariant` reads tile sizes, lanes and
//! operand sources from it, and the cross-backend shader test enumerates it. Design of the kernels: see
//! `/shaders/matmul_sw.wgsl.in`, `/shaders/matmul_sw_kernel.wgsl.in` and BENCHMARKS.md.

use super::shader_id::Shader;

/// Where a software matmul reads A and B.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operands {
    /// Storage buffers (vec4 loads).
    Buffers,
    /// rgba32float texture copies (`PlanStep::FillTexture`): a texel fetch is a gather without the per-lane
    /// loop and bounds check of a storage load on llvmpipe (~1.7x cheaper, measured).
    Textures,
}

/// How a software matmul gets rows of A to its lanes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowShare {
    /// One vec4 load per 8 rows and `subgroupBroadcast` with a constant lane (needs SUBGROUP).
    Subgroup,
    /// Every lane loads every row at the same (uniform) address: no subgroups needed.
    UniformLoads,
}

/// How C is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CStore {
    /// Each lane stores its vec4s (scalars when N is ragged).
    PerLane,
    /// Lane 0 stores every float at an address llvmpipe sees as uniform (immediates; needs N % 4 == 0).
    Uniform,
}

/// One generated software matmul kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SwMatmulKernel {
    pub shader: Shader,
    pub entry: &'static str,
    /// Rows of C per workgroup.
    pub rows: usize,
    /// vec4 column blocks per lane (a tile is `4 * lanes * col_vecs` columns).
    pub col_vecs: usize,
    pub operands: Operands,
    pub rows_by: RowShare,
    pub store: CStore,
    /// Groups of 4 k-steps per loop trip (K must be a multiple of `4 * k_groups`).
    pub k_groups: usize,
    /// Invocations per workgroup = the subgroup width the kernel is written for (llvmpipe: 8, 16 with
    /// `LP_NATIVE_VECTOR_WIDTH=512`).
    pub lanes: usize,
}

impl SwMatmulKernel {
    pub const fn cols(&self) -> usize {
        4 * self.lanes * self.col_vecs
    }
    pub const fn k_step(&self) -> usize {
        4 * self.k_groups
    }
    pub fn uses_subgroups(&self) -> bool {
        self.rows_by == RowShare::Subgroup
    }
}

// One table row per call: positional arguments keep the table readable.
#[allow(clippy::too_many_arguments)]
const fn sw(
    shader: Shader,
    entry: &'static str,
    rows: usize,
    col_vecs: usize,
    operands: Operands,
    rows_by: RowShare,
    store: CStore,
    k_groups: usize,
    lanes: usize,
) -> SwMatmulKernel {
    SwMatmulKernel {
        shader,
        entry,
        rows,
        col_vecs,
        operands,
        rows_by,
        store,
        k_groups,
        lanes,
    }
}

use CStore::{PerLane, Uniform};
use Operands::{Buffers, Textures};
use RowShare::{Subgroup, UniformLoads};

/// Every generated software matmul kernel, in file order.
pub const SW_MATMUL_KERNELS: &[SwMatmulKernel] = &[
    sw(
        Shader::MatmulSw,
        "mm_sg_64x64",
        64,
        2,
        Buffers,
        Subgroup,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sg_16x64",
        16,
        2,
        Buffers,
        Subgroup,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sg_32x128",
        32,
        4,
        Buffers,
        Subgroup,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sgt_64x64",
        64,
        2,
        Textures,
        Subgroup,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sgt_32x128",
        32,
        4,
        Textures,
        Subgroup,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sgt8_64x64",
        64,
        2,
        Textures,
        Subgroup,
        PerLane,
        2,
        8,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sg16_64x64",
        64,
        1,
        Buffers,
        Subgroup,
        PerLane,
        1,
        16,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sg16_64x128",
        64,
        2,
        Buffers,
        Subgroup,
        PerLane,
        1,
        16,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sgt16_64x64",
        64,
        1,
        Textures,
        Subgroup,
        PerLane,
        1,
        16,
    ),
    sw(
        Shader::MatmulSw,
        "mm_sgt16_64x128",
        64,
        2,
        Textures,
        Subgroup,
        PerLane,
        1,
        16,
    ),
    sw(
        Shader::MatmulSwUs,
        "mm_sgt16us_64x64",
        64,
        1,
        Textures,
        Subgroup,
        Uniform,
        1,
        16,
    ),
    sw(
        Shader::MatmulSwUs,
        "mm_sgt16us_128x64",
        128,
        1,
        Textures,
        Subgroup,
        Uniform,
        1,
        16,
    ),
    sw(
        Shader::MatmulSwUs,
        "mm_sgtus_64x64",
        64,
        2,
        Textures,
        Subgroup,
        Uniform,
        1,
        8,
    ),
    sw(
        Shader::MatmulSwu,
        "mm_u_32x64",
        32,
        2,
        Buffers,
        UniformLoads,
        PerLane,
        1,
        8,
    ),
    sw(
        Shader::MatmulSwu,
        "mm_ut_32x64",
        32,
        2,
        Textures,
        UniformLoads,
        PerLane,
        1,
        8,
    ),
];

/// The spec entry of a generated matmul entry point.
pub fn sw_matmul_kernel(entry: &str) -> Option<&'static SwMatmulKernel> {
    SW_MATMUL_KERNELS.iter().find(|k| k.entry == entry)
}

const MATMUL_SW_COMMON: &str = include_str!("../../shaders/matmul_sw.wgsl.in");
const MATMUL_SW_PER_LANE: &str = include_str!("../../shaders/matmul_sw_per_lane.wgsl.in");
const MATMUL_SW_UNIFORM: &str = include_str!("../../shaders/matmul_sw_uniform.wgsl.in");
const MATMUL_SW_KERNEL: &str = include_str!("../../shaders/matmul_sw_kernel.wgsl.in");
const ATTENTION_IN: &str = include_str!("../../shaders/attention.wgsl.in");
const DECODE_IN: &str = include_str!("../../shaders/decode.wgsl.in");

/// The generated text of one module (without `common.wgsl`), or None for a hand-written one
/// (`Shader::is_generated`).
pub fn generate(shader: Shader) -> Option<String> {
    Some(match shader {
        Shader::MatmulSw | Shader::MatmulSwUs | Shader::MatmulSwu => matmul_sw_file(shader),
        Shader::Attention => format!(
            "{}{}{LANE_STANDINS}{}",
            generated_note("attention.wgsl.in"),
            count_consts(),
            expand(ATTENTION_IN)
        ),
        Shader::AttentionSg => format!(
            "{}{}{}",
            generated_note("attention.wgsl.in"),
            count_consts(),
            subgroup_broadcasts(&expand(ATTENTION_IN))
        ),
        Shader::Decode => format!(
            "{}{}{}",
            generated_note("decode.wgsl.in"),
            count_consts(),
            expand(DECODE_IN)
        ),
        Shader::Elementwise
        | Shader::Reduce
        | Shader::Matmul
        | Shader::Shape
        | Shader::Softmax
        | Shader::LayerNorm
        | Shader::Embedding
        | Shader::Optim
        | Shader::Vq
        | Shader::Sample
        | Shader::Ppo => return None,
    })
}

fn generated_note(template: &str) -> String {
    format!(
        "// Generated at run time by src/gpu/shadergen.rs from shaders/{template}; edit those.\n"
    )
}

/// `TEXTURE_ROW_TEXELS` as the mask and shift the texture loads use (a power of two: checked at compile time).
fn texture_row_consts() -> String {
    const W: u32 = super::TEXTURE_ROW_TEXELS;
    const _: () = assert!(W.is_power_of_two());
    format!(
        "const TEXTURE_ROW_MASK: u32 = {}u;\nconst TEXTURE_ROW_SHIFT: u32 = {}u;\n",
        W - 1,
        W.trailing_zeros()
    )
}

fn matmul_sw_file(shader: Shader) -> String {
    let store = if shader == Shader::MatmulSwUs {
        MATMUL_SW_UNIFORM
    } else {
        MATMUL_SW_PER_LANE
    };
    let heads: String = SW_MATMUL_KERNELS
        .iter()
        .filter(|k| k.shader == shader)
        .map(matmul_sw_head)
        .collect();
    let table = "//#table SW_MATMUL_KERNELS\n";
    assert!(
        MATMUL_SW_KERNEL.contains(table),
        "matmul_sw_kernel.wgsl.in lost its {table}"
    );
    let kernels = expand(&MATMUL_SW_KERNEL.replace(table, &heads));
    format!(
        "{}{}{}{}{}\n{kernels}",
        generated_note(
            "matmul_sw.wgsl.in, matmul_sw_kernel.wgsl.in and the kernel table SW_MATMUL_KERNELS"
        ),
        texture_row_consts(),
        count_consts(),
        MATMUL_SW_COMMON,
        store
    )
}

/// The `//#kernel` line of one table entry (parameters and flags: see `matmul_sw_kernel.wgsl.in`).
fn matmul_sw_head(k: &SwMatmulKernel) -> String {
    let src = if k.operands == Textures { "tex" } else { "buf" };
    let flag = |on: bool, name: &str| {
        if on {
            name.to_string()
        } else {
            format!("!{name}")
        }
    };
    format!(
        "//#kernel {} {} {} RM={} LANES={} CV={} COLS={} KS={} RQ={} G4={} LA=la_{src} LB=lb_{src}\n",
        k.entry,
        flag(k.uses_subgroups(), "SG"),
        flag(k.store == Uniform, "US"),
        k.rows,
        k.lanes,
        k.col_vecs,
        k.cols(),
        k.k_groups,
        k.rows / k.lanes,
        k.lanes / 4,
    )
}

/// Head-dim vec4s the unrolled attention and decode kernels hold in registers (`override DV <= 16`): the
/// largest head dim the plans accept is 4 times this.
pub const UNROLLED_HEAD_VECS: usize = 16;
pub const MAX_HEAD_DIM: usize = 4 * UNROLLED_HEAD_VECS;
/// Keys per online-softmax block (`KB`): attention's workgroup is one block of lanes.
pub const KEY_BLOCK: usize = 8;
/// Rows per register tile of the decode kernel's matmuls (`RT`).
pub const ROW_TILE: usize = 8;

/// One count a template's loops may be bounded by: the name, the copies an unrolled loop gets, and whether
/// each copy is guarded by `if N < NAME` (a bound set at pipeline creation, at most `copies`).
type Count<'a> = (&'a str, usize, bool);

/// The counts every template knows (a kernel family adds its numeric parameters): the head-dim loop
/// (`override DV`, its copies constant-folded once DV is set), the key block, the decode row tile and the 4
/// components of a vec4. With constant indices the per-invocation arrays of vec4 become registers:
/// llvmpipe does not unroll these loops itself and lowers dynamically indexed private arrays to slow
/// per-lane memory.
const COUNTS: [Count<'static>; 4] = [
    ("DV", UNROLLED_HEAD_VECS, true),
    ("KB", KEY_BLOCK, false),
    ("RT", ROW_TILE, false),
    ("V4", 4, false),
];

/// The unguarded counts as the WGSL constants the templates use outside the unrolled loops.
fn count_consts() -> String {
    COUNTS
        .iter()
        .filter(|c| !c.2)
        .map(|(name, n, _)| format!("const {name}: u32 = {n}u;\n"))
        .collect()
}

/// The one way templates (`shaders/*.wgsl.in`) become WGSL: kernel families instantiated (`instantiate`:
/// per entry its tagged lines, loops over its parameters unrolled, parameters substituted, literal
/// expressions folded, `//#registers` arrays split, all within the entry's function), then every remaining
/// loop bounded by a `COUNTS` name unrolled (`unroll`: the text outside families, e.g. decode's).
pub fn expand(src: &str) -> String {
    unroll(&instantiate(src), &COUNTS)
}

/// Unrolls every loop written `for (var X = 0u; X < NAME; X++) {` whose NAME is one of `counts`, outermost
/// first (nested ones inside each copy): one `{ body }` per copy with the word X replaced by the copy's
/// number. Other loops are left alone.
pub fn unroll(src: &str, counts: &[Count]) -> String {
    const FOR: &str = "for (var ";
    let mut out = String::with_capacity(src.len() * 4);
    let mut rest = src;
    while let Some(at) = rest.find(FOR) {
        let Some((var, count, header_len)) = unrolled_loop(&rest[at..], counts) else {
            out.push_str(&rest[..at + FOR.len()]);
            rest = &rest[at + FOR.len()..];
            continue;
        };
        let body_start = at + header_len;
        let bytes = rest.as_bytes();
        let (mut i, mut depth) = (body_start, 1);
        while depth > 0 {
            match bytes.get(i) {
                Some(b'{') => depth += 1,
                Some(b'}') => depth -= 1,
                Some(_) => {}
                None => panic!("unbalanced braces in the loop `{}`", &rest[at..body_start]),
            }
            i += 1;
        }
        let body = unroll(&rest[body_start..i - 1], counts);
        let (name, copies, guarded) = count;
        let unrolled: Vec<String> = (0..*copies)
            .map(|n| {
                let b = replace_word(&body, var, &format!("{n}u"));
                if *guarded {
                    format!("if {n}u < {name} {{{b}}}")
                } else {
                    format!("{{{b}}}")
                }
            })
            .collect();
        out.push_str(&rest[..at]);
        out.push_str(&unrolled.join("\n"));
        rest = &rest[i..];
    }
    out.push_str(rest);
    out
}

/// If `text` starts with a loop `for (var X = 0u; X < NAME; X++) {` over one of `counts`: X, its count and
/// the header's length.
fn unrolled_loop<'a, 'c>(
    text: &'a str,
    counts: &'c [Count<'c>],
) -> Option<(&'a str, &'c Count<'c>, usize)> {
    let line = &text[..text.find('\n').unwrap_or(text.len())];
    let after = line.strip_prefix("for (var ")?;
    let var = &after[..after.find(' ')?];
    let rest = after[var.len()..].strip_prefix(" = 0u; ")?;
    let rest = rest.strip_prefix(var)?.strip_prefix(" < ")?;
    let bound = &rest[..rest.find(';')?];
    let tail = format!("; {var}++) {{");
    rest[bound.len()..].starts_with(&tail).then_some(())?;
    let count = counts.iter().find(|c| c.0 == bound)?;
    let header_len = line.len() - rest.len() + bound.len() + tail.len();
    Some((var, count, header_len))
}

/// Expands a template's kernel families: a run of `//#kernel NAME WORD...` lines, then the body up to
/// `//#end`, gives one copy of the body per `//#kernel` line. A WORD is a flag (`FLAG` on, `!FLAG` off) or
/// a parameter `KEY=VALUE`. In each copy, lines tagged `//? FLAG...` are kept only where every tag holds
/// (`FLAG`: the entry has it on, `!FLAG`: not), their tag removed; loops bounded by a numeric parameter (or a
/// `COUNTS` name) are unrolled; then every whole word KEY becomes its VALUE (a number `N` as `Nu`), literal
/// expressions are folded (`fold_literals`), register arrays split (`registers`, scoped to the entry's own
/// function) and `KERNEL` becomes the entry's NAME. So entry points that share one computation but differ in tile sizes or
/// bindings (a pipeline's layout holds every binding its entry references) have one body in the template.
/// Panics on a malformed family or a tag naming no flag of the family (a typo would drop lines silently).
pub fn instantiate(src: &str) -> String {
    const HEAD: &str = "//#kernel ";
    let mut out = String::with_capacity(src.len() * 2);
    let mut lines = src.lines();
    while let Some(line) = lines.next() {
        if !line.starts_with(HEAD) {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let mut heads = vec![line];
        let mut body = vec![];
        for l in lines.by_ref() {
            if l.trim() == "//#end" {
                break;
            }
            if l.starts_with(HEAD) && body.is_empty() {
                heads.push(l);
            } else {
                assert!(!l.starts_with(HEAD), "{l}: //#kernel inside a body");
                body.push(l);
            }
        }
        let entries: Vec<KernelHead> = heads
            .iter()
            .map(|h| KernelHead::parse(&h[HEAD.len()..]))
            .collect();
        let known = |flag: &str| {
            entries
                .iter()
                .any(|e| e.on.contains(&flag) || e.off.contains(&flag))
        };
        for entry in &entries {
            let mut text = String::new();
            for l in &body {
                let (code, keep) = match l.find("//? ") {
                    Some(at) => {
                        let keep = l[at + 4..].split_whitespace().all(|w| {
                            let (want, flag) =
                                w.strip_prefix('!').map_or((true, w), |f| (false, f));
                            assert!(known(flag), "{l}: the tag names no flag of {heads:?}");
                            entry.on.contains(&flag) == want
                        });
                        (l[..at].trim_end(), keep)
                    }
                    None => (*l, true),
                };
                if keep {
                    text.push_str(code);
                    text.push('\n');
                }
            }
            let mut counts = COUNTS.to_vec();
            for (key, value) in &entry.params {
                if let Ok(n) = value.parse::<usize>() {
                    counts.push((key, n, false));
                }
            }
            let mut text = unroll(&text, &counts);
            for (key, value) in &entry.params {
                let with = if value.parse::<usize>().is_ok() {
                    format!("{value}u")
                } else {
                    value.to_string()
                };
                text = replace_word(&text, key, &with);
            }
            let text = registers(&fold_literals(&text));
            out.push_str(&replace_word(&text, "KERNEL", entry.name));
        }
    }
    out
}

/// Every delimited expression made of `u32` literals alone (between `(`, `[` or `,` and `,`, `)` or `]`,
/// e.g. an index `[13u / 8u]` or a broadcast lane `, 2u * 1u + 5u / 4u)`) replaced by its value. WGSL would
/// fold them too, but naga's front end types a function's expressions in time quadratic in their number, so
/// an unrolled body must not carry them (measured: 5x the parse time of the matmul module).
fn fold_literals(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    let mut rest = src;
    while let Some(open) = rest.find(['(', '[', ',']) {
        out.push_str(&rest[..=open]);
        rest = &rest[open + 1..];
        let Some(close) = rest.find(['(', '[', ',', ')', ']']) else {
            continue;
        };
        let span = &rest[..close];
        let ends = matches!(rest.as_bytes()[close], b',' | b')' | b']');
        if ends && span.contains(['+', '-', '*', '/', '%']) {
            if let Some(v) = eval_u32(span) {
                let lead = &span[..span.len() - span.trim_start().len()];
                out.push_str(&format!("{lead}{v}u"));
                rest = &rest[close..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// The value of `a op b op ...` over `u32` literals (`13u`) and `+ - * / %` with WGSL's precedence, or None
/// if `text` is anything else. Panics on overflow or division by zero (a template bug).
fn eval_u32(text: &str) -> Option<u64> {
    let mut terms: Vec<u64> = vec![];
    let mut adds: Vec<char> = vec![];
    let mut product: Option<u64> = None;
    let mut mul = '*';
    let mut want_number = true;
    for tok in text.split_whitespace() {
        if want_number {
            let n: u64 = tok.strip_suffix('u')?.parse().ok()?;
            product = Some(match (product, mul) {
                (None, _) => n,
                (Some(p), '*') => p.checked_mul(n).filter(|&v| v <= u32::MAX as u64)?,
                (Some(p), '/') => p.checked_div(n).expect("literal division by zero"),
                (Some(p), _) => p.checked_rem(n).expect("literal remainder by zero"),
            });
        } else {
            match tok {
                "*" | "/" | "%" => mul = tok.chars().next().unwrap(),
                "+" | "-" => {
                    terms.push(product.take()?);
                    adds.push(tok.chars().next().unwrap());
                    mul = '*';
                }
                _ => return None,
            }
        }
        want_number = !want_number;
    }
    if want_number {
        return None;
    }
    terms.push(product?);
    let mut v = terms[0];
    for (t, op) in terms[1..].iter().zip(adds) {
        v = if op == '+' {
            v + t
        } else {
            v.checked_sub(*t).expect("literal underflow")
        };
    }
    Some(v)
}

/// Private arrays declared on a line ending `//#registers` (`var NAME: array<...>;`, literal sizes) become
/// one variable per element (`NAME_i_j`), every use `NAME[i][j]` with literal indices its variable: what
/// llvmpipe needs them to be (registers) and what naga parses fastest. A non-literal index panics.
fn registers(src: &str) -> String {
    const MARK: &str = "//#registers";
    let mut arrays: Vec<(String, Vec<usize>)> = vec![];
    let mut out = String::with_capacity(src.len());
    for line in src.lines() {
        let Some(decl) = line.strip_suffix(MARK) else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let decl = decl.trim();
        let parse = || -> Option<(String, Vec<usize>, String)> {
            let (name, mut ty) = decl
                .strip_prefix("var ")?
                .strip_suffix(';')?
                .split_once(": ")?;
            let mut dims = vec![];
            while let Some(inner) = ty.strip_prefix("array<") {
                let inner = inner.strip_suffix('>')?;
                let (elem, n) = inner.rsplit_once(", ")?;
                dims.push(n.trim_end_matches('u').parse().ok()?);
                ty = elem;
            }
            Some((name.to_string(), dims, ty.to_string()))
        };
        let (name, dims, elem) =
            parse().unwrap_or_else(|| panic!("{line}: not `var NAME: array<T, N>;`"));
        let indent = &line[..line.len() - line.trim_start().len()];
        let vars: Vec<String> = element_suffixes(&dims)
            .iter()
            .map(|sfx| format!("var {name}{sfx}: {elem};"))
            .collect();
        out.push_str(&format!("{indent}{}\n", vars.join(" ")));
        arrays.push((name, dims));
    }
    for (name, dims) in &arrays {
        out = replace_indexed(&out, name, dims.len());
    }
    out
}

/// `_i_j...` for every index tuple of an array of `dims` (outermost first).
fn element_suffixes(dims: &[usize]) -> Vec<String> {
    dims.iter().fold(vec![String::new()], |acc, &n| {
        acc.iter()
            .flat_map(|p| (0..n).map(move |i| format!("{p}_{i}")))
            .collect()
    })
}

/// Every `name[i]...[k]` (`depth` literal indices) as `name_i_..._k`.
fn replace_indexed(text: &str, name: &str, depth: usize) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let (mut last, mut from) = (0, 0);
    while let Some(off) = text[from..].find(name) {
        let at = from + off;
        let mut end = at + name.len();
        from = end;
        if (at > 0 && is_word(b[at - 1])) || b.get(end) != Some(&b'[') {
            continue;
        }
        let mut var = name.to_string();
        for k in 0..depth {
            assert!(
                b.get(end) == Some(&b'['),
                "{name}: indexed with {k} of its {depth} indices"
            );
            let close = end + text[end..].find(']').unwrap();
            let idx = text[end + 1..close].trim().trim_end_matches('u');
            let i: usize = idx.parse().unwrap_or_else(|_| {
                panic!("{name}[{idx}]: a register array takes literal indices only")
            });
            var += &format!("_{i}");
            end = close + 1;
        }
        out.push_str(&text[last..at]);
        out.push_str(&var);
        last = end;
        from = end;
    }
    out.push_str(&text[last..]);
    out
}

/// One `//#kernel` line: the entry's name, its flags on and off, its parameters.
struct KernelHead<'a> {
    name: &'a str,
    on: Vec<&'a str>,
    off: Vec<&'a str>,
    params: Vec<(&'a str, &'a str)>,
}

impl<'a> KernelHead<'a> {
    fn parse(words: &'a str) -> Self {
        let mut words = words.split_whitespace();
        let name = words
            .next()
            .unwrap_or_else(|| panic!("//#kernel {words:?}: no name"));
        let mut head = KernelHead {
            name,
            on: vec![],
            off: vec![],
            params: vec![],
        };
        for w in words {
            if let Some((key, value)) = w.split_once('=') {
                assert!(
                    !key.is_empty() && !value.is_empty(),
                    "{name}: malformed parameter {w}"
                );
                head.params.push((key, value));
            } else if let Some(flag) = w.strip_prefix('!') {
                head.off.push(flag);
            } else {
                head.on.push(w);
            }
        }
        head
    }
}

fn is_word(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

/// `text` with every whole-word `word` replaced.
fn replace_word(text: &str, word: &str, with: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut last = 0;
    let mut from = 0;
    while let Some(off) = text[from..].find(word) {
        let at = from + off;
        let end = at + word.len();
        let before_ok = at == 0 || !is_word(b[at - 1]);
        let after_ok = end == b.len() || !is_word(b[end]);
        if before_ok && after_ok {
            out.push_str(&text[last..at]);
            out.push_str(with);
            last = end;
        }
        from = end;
    }
    out.push_str(&text[last..]);
    out
}

/// attention_sg: the template's `bcast4` / `bcast1` / `bcastf` are `subgroupBroadcast` (lane index a
/// constant once unrolled).
fn subgroup_broadcasts(src: &str) -> String {
    let mut out = src.to_string();
    for f in ["bcast4(", "bcast1(", "bcastf("] {
        out = replace_prefixed_call(&out, f, "subgroupBroadcast(");
    }
    out
}

fn replace_prefixed_call(text: &str, call: &str, with: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let (mut last, mut from) = (0, 0);
    while let Some(off) = text[from..].find(call) {
        let at = from + off;
        if at == 0 || !is_word(b[at - 1]) {
            out.push_str(&text[last..at]);
            out.push_str(with);
            last = at + call.len();
        }
        from = at + call.len();
    }
    out.push_str(&text[last..]);
    out
}

/// attention (no subgroups): never-called stand-ins for the broadcasts (LANE_LOADS is false there), so the
/// module validates without the SUBGROUP feature.
const LANE_STANDINS: &str = "
fn bcast4(x: vec4<f32>, lane: u32) -> vec4<f32> { return x; }
fn bcast1(x: u32, lane: u32) -> u32 { return x; }
fn bcastf(x: f32, lane: u32) -> f32 { return x; }
";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unroll_nests_and_guards() {
        let src = "a; for (var d = 0u; d < DV; d++) { x[d] += y; for (var jj = 0u; jj < KB; jj++) { z(d, jj); } } b;";
        let out = unroll(src, &COUNTS);
        assert!(!out.contains("for (var"), "{out}");
        assert!(
            out.starts_with("a; if 0u < DV { x[0u] += y; { z(0u, 0u); }\n{ z(0u, 1u); }"),
            "{out}"
        );
        assert!(out.contains("if 15u < DV { x[15u] += y; "));
        assert!(out.contains("{ z(15u, 7u); }"));
        assert_eq!(out.matches("z(").count(), 16 * 8);
        assert!(out.ends_with("} b;"));
        // whole words only
        assert_eq!(replace_word("d dd d_ (d)", "d", "1u"), "1u dd d_ (1u)");
        assert_eq!(
            subgroup_broadcasts("bcast4(a, 1u) + xbcast1(b) + bcastf(c)"),
            "subgroupBroadcast(a, 1u) + xbcast1(b) + subgroupBroadcast(c)"
        );
    }

    #[test]
    fn instantiate_copies_families_and_keeps_tagged_lines() {
        let src = "a\n//#kernel k1 X\n//#kernel k2 Y\nfn KERNEL() {\n  x;   //? X\n  y; //? Y\n  \
                   n; //? !X\n  both; //? X Y\n}\n//#end\nb\n";
        assert_eq!(
            instantiate(src),
            "a\nfn k1() {\n  x;\n}\nfn k2() {\n  y;\n  n;\n}\nb\n"
        );
        let typo = std::panic::catch_unwind(|| instantiate("//#kernel k X\nz; //? Z\n//#end\n"));
        assert!(typo.is_err(), "a tag naming no flag is refused");
        // The attention template: every backward entry point, each once.
        let out = instantiate(ATTENTION_IN);
        for e in [
            "attn_bwd_dq",
            "attn_bwd_dq_st",
            "attn_bwd_dkv",
            "attn_bwd_dk",
            "attn_bwd_dv",
        ] {
            assert_eq!(out.matches(&format!("fn {e}(")).count(), 1, "{e}");
        }
        // No directive, tag or template name is left in the code (the template's comments mention them).
        let code = out.lines().filter(|l| !l.trim_start().starts_with("// "));
        assert!(code
            .clone()
            .all(|l| !l.contains("//#") && !l.contains("//?") && !l.contains("KERNEL")));
        assert!(code.clone().count() > 100);
    }

    #[test]
    fn instantiate_takes_parameters_and_flags_off() {
        let src = "//#kernel a !F N=2 LD=la_tex\n//#kernel b F N=3 LD=la_buf\nfn KERNEL() {\n  \
                   for (var i = 0u; i < N; i++) { LD(i * N); }\n  f; //? F\n  g; //? !F\n}\n//#end\n";
        assert_eq!(
            instantiate(src),
            "fn a() {\n  { la_tex(0u); }\n{ la_tex(2u); }\n  g;\n}\n\
             fn b() {\n  { la_buf(0u); }\n{ la_buf(3u); }\n{ la_buf(6u); }\n  f;\n}\n"
        );
        // A loop over an unknown bound is left alone.
        let kept = "for (var j = 0u; j < n; j++) { x(j); }";
        assert_eq!(unroll(kept, &COUNTS), kept);
    }

    #[test]
    fn literals_fold_and_register_arrays_split() {
        assert_eq!(
            fold_literals("f(a[13u / 8u], 2u * 1u + 13u % 8u / 4u, x - 2u + 3u, (2u - 1u) * x)"),
            "f(a[1u], 3u, x - 2u + 3u, (1u) * x)"
        );
        assert_eq!(eval_u32("7u - 2u - 1u"), Some(4));
        assert_eq!(eval_u32("2u + 3u * 4u % 5u"), Some(4));
        assert_eq!(eval_u32("2 * 3u"), None);
        let src = "  var acc: array<array<vec4<f32>, 2u>, 3u>; //#registers\n  acc[2u][1u] = acc[0u][0u] + xacc[1u];\n";
        assert_eq!(
            registers(src),
            "  var acc_0_0: vec4<f32>; var acc_0_1: vec4<f32>; var acc_1_0: vec4<f32>; var acc_1_1: vec4<f32>; \
             var acc_2_0: vec4<f32>; var acc_2_1: vec4<f32>;\n  acc_2_1 = acc_0_0 + xacc[1u];\n"
        );
        let dynamic = std::panic::catch_unwind(|| {
            registers("var r: array<u32, 2u>; //#registers\nr[i] = 0u;\n")
        });
        assert!(
            dynamic.is_err(),
            "a register array indexed at run time is refused"
        );
    }

    #[test]
    fn matmul_modules_leave_no_template_word() {
        for shader in [Shader::MatmulSw, Shader::MatmulSwUs, Shader::MatmulSwu] {
            let out = generate(shader).unwrap();
            for k in SW_MATMUL_KERNELS.iter().filter(|k| k.shader == shader) {
                assert_eq!(
                    out.matches(&format!("fn {}(", k.entry)).count(),
                    1,
                    "{}",
                    k.entry
                );
            }
            let code: String = out
                .lines()
                .filter(|l| !l.trim_start().starts_with("//") && !l.starts_with("const "))
                .collect::<Vec<_>>()
                .join("\n");
            for word in [
                "RM", "LANES", "CV", "COLS", "KS", "RQ", "G4", "LA", "LB", "V4", "KERNEL",
            ] {
                assert!(
                    !code.contains(&format!(" {word}")),
                    "{shader:?}: {word} left"
                );
            }
            assert!(!code.contains("//?") && !code.contains("//#"), "{shader:?}");
            // Rolled: the k loop of each kernel and the hand-written parts' loops.
            let kernels = SW_MATMUL_KERNELS
                .iter()
                .filter(|k| k.shader == shader)
                .count();
            let hand = [MATMUL_SW_COMMON, MATMUL_SW_PER_LANE, MATMUL_SW_UNIFORM];
            let rolled = |s: &str| s.matches("for (var").count();
            let store = if shader == Shader::MatmulSwUs {
                hand[2]
            } else {
                hand[1]
            };
            assert_eq!(
                rolled(&code),
                kernels + rolled(hand[0]) + rolled(store),
                "{shader:?}"
            );
        }
    }

    #[test]
    fn kernel_table_is_consistent() {
        for k in SW_MATMUL_KERNELS {
            assert!(k.rows % k.lanes == 0 || k.rows_by == UniformLoads, "{k:?}");
            assert!(k.lanes % 4 == 0, "{k:?}");
            assert_eq!(k.store == Uniform, k.shader == Shader::MatmulSwUs, "{k:?}");
            assert_eq!(
                k.rows_by == UniformLoads,
                k.shader == Shader::MatmulSwu,
                "{k:?}"
            );
            assert!(k.rows_by == Subgroup || k.store == PerLane, "{k:?}");
        }
        let mut entries: Vec<_> = SW_MATMUL_KERNELS.iter().map(|k| k.entry).collect();
        entries.sort();
        entries.dedup();
        assert_eq!(
            entries.len(),
            SW_MATMUL_KERNELS.len(),
            "entry names are unique"
        );
    }
}
