//! The kernel sources, which `build.rs` expands from the templates in `shaders/` (this test
//! includes `build.rs` and runs the same code). Fails when
//! - a variant's WGSL is not the one the golden list `shaders/kernels.golden` fingerprints, or
//!   the list names a variant that no longer exists: a template, a Params struct or the
//!   preprocessor changed what a kernel compiles. Review the change (`robouniview kernels --show
//!   NAME` prints a variant's expansion), then rewrite the list with
//!   `ROBOUNIVIEW_BLESS=1 cargo test --release -p robouniview --test it kernel_sources`;
//! - the library's compiled-in sources are not what the templates expand to now;
//! - a variant does not parse or validate as WGSL (naga, wgpu's own front end);
//! - a kernel's uniform `struct Params` differs from its Rust struct in `ops::params` in member
//!   names, types, offsets or size;
//! - the preprocessor's directives, expressions or error messages misbehave (the unit tests at
//!   the end, on small templates written here).

#[path = "../../build.rs"]
#[allow(dead_code)]
mod build_script;

use std::path::{Path, PathBuf};

use build_script::{expand, generate_all, variants, Variant};
use robouniview::internals::gpu::kernels;
use robouniview::internals::ops::{params, Activation};

fn shaders() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shaders")
}

/// Line (1-based) where two texts first differ.
fn first_difference(a: &str, b: &str) -> usize {
    a.lines().zip(b.lines()).position(|(x, y)| x != y).unwrap_or(a.lines().count().min(b.lines().count())) + 1
}

/// FNV-1a (64 bits) of a variant's expansion: the golden list's fingerprint.
fn fingerprint(text: &str) -> u64 {
    text.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100000001b3))
}

/// The golden list: one line per variant, its name, fingerprint and line count.
fn golden_lines(generated: &[build_script::Generated]) -> String {
    let mut text = String::from(
        "# Every kernel variant build.rs expands from shaders/*.wgsl: name, FNV-1a 64 of its WGSL, lines.\n\
         # A changed line is a kernel that compiles differently: review it with\n\
         # `robouniview kernels --show NAME`, then rewrite this file with\n\
         # `ROBOUNIVIEW_BLESS=1 cargo test --release -p robouniview --test it kernel_sources`.\n",
    );
    for g in generated {
        text.push_str(&format!("{} {:016x} {}\n", g.variant.name, fingerprint(&g.source), g.source.lines().count()));
    }
    text
}

#[test]
fn generated_kernels_match_the_golden_list() {
    let generated = generate_all(&shaders()).unwrap();
    let built: Vec<&str> = kernels::ALL.iter().map(|k| k.name).collect();
    let expanded: Vec<&str> = generated.iter().map(|g| g.variant.name.as_str()).collect();
    assert_eq!(built, expanded, "the library was built from other templates than shaders/ holds");
    for (k, g) in kernels::ALL.iter().zip(&generated) {
        assert!(
            k.source == g.source,
            "{}: compiled-in source differs from the templates' expansion at line {}",
            k.name,
            first_difference(k.source, &g.source)
        );
        assert_eq!((k.template, k.defines.len()), (g.variant.template.as_str(), g.variant.defines.len()), "{}", k.name);
    }

    let path = shaders().join("kernels.golden");
    let want = golden_lines(&generated);
    if std::env::var_os("ROBOUNIVIEW_BLESS").is_some() {
        std::fs::write(&path, &want).unwrap();
        return;
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    let lines = |t: &str| t.lines().filter(|l| !l.starts_with('#')).map(String::from).collect::<Vec<_>>();
    let (have, want) = (lines(&have), lines(&want));
    let mut problems: Vec<String> = want.iter().filter(|l| !have.contains(l)).map(|l| format!("now:       {l}")).collect();
    problems.extend(have.iter().filter(|l| !want.contains(l)).map(|l| format!("committed: {l}")));
    assert!(
        problems.is_empty(),
        "kernel expansions differ from shaders/kernels.golden:\n{}\nReview each with `robouniview kernels --show NAME`, then \
         ROBOUNIVIEW_BLESS=1 cargo test --release -p robouniview --test it kernel_sources",
        problems.join("\n")
    );
}

fn parse(k: &kernels::KernelText) -> naga::Module {
    naga::front::wgsl::parse_str(k.source).unwrap_or_else(|e| panic!("{}: {}", k.name, e.emit_to_string(k.source)))
}

#[test]
fn every_variant_is_valid_wgsl() {
    // What the kernels need beyond core WGSL: subgroups and 64-bit integers (the CPU kernels; the
    // host checks the adapter has them) and unpack2x16float (the f16 weight kernels; wgpu grants
    // it with the downlevel flag SHADER_F16_IN_F32, which Vulkan, Metal and DX12 devices have).
    // Only the variants that enable them get f16 arithmetic (`enable f16;`, the SHADER_F16
    // feature) and cooperative matrices (`enable wgpu_cooperative_matrix;`, the experimental
    // feature): the host uses those only on adapters with the feature.
    use naga::valid::Capabilities;
    let base = Capabilities::SUBGROUP | Capabilities::SHADER_INT64 | Capabilities::SHADER_FLOAT16_IN_FLOAT32;
    for k in kernels::ALL {
        let module = parse(k);
        let mut caps = base;
        if k.source.contains("\nenable f16;") {
            caps |= Capabilities::SHADER_FLOAT16;
        }
        if k.source.contains("\nenable wgpu_cooperative_matrix;") {
            caps |= Capabilities::COOPERATIVE_MATRIX;
        }
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}: {}", k.name, e.emit_to_string(k.source)));
        assert!(module.entry_points.iter().any(|e| e.name == "main"), "{}: no entry point `main`", k.name);
    }
}

/// The Rust struct a kernel's Params were written from, named in the line `#params` writes; it is
/// also the type parameter of the kernel's `KernelSource<P>` (`k.params`).
fn rust_params(k: &kernels::KernelText) -> &'static robouniview::internals::ops::ParamsLayout {
    let marker = "// Params: robouniview::ops::params::";
    let line = k.source.lines().find_map(|l| l.strip_prefix(marker)).unwrap_or_else(|| panic!("{}: no `#params`", k.name));
    let name = line.split_whitespace().next().unwrap();
    assert_eq!(name, k.params, "{}: typed as KernelSource<{}> but its WGSL Params are {name}'s", k.name, k.params);
    params::ALL.iter().find(|p| p.name == name).unwrap_or_else(|| panic!("{}: no Params struct {name}", k.name))
}

#[test]
fn params_layouts_match_the_rust_structs() {
    let mut used = Vec::new();
    for k in kernels::ALL {
        let module = parse(k);
        let rust = rust_params(k);
        used.push(rust.name);
        let uniform = module
            .global_variables
            .iter()
            .map(|(_, g)| g)
            .find(|g| g.space == naga::AddressSpace::Uniform && g.binding.as_ref().is_some_and(|b| (b.group, b.binding) == (0, 0)))
            .unwrap_or_else(|| panic!("{}: no uniform at group 0 binding 0", k.name));
        let ty = &module.types[uniform.ty];
        let naga::TypeInner::Struct { members, span } = &ty.inner else { panic!("{}: the uniform is not a struct", k.name) };
        let got: Vec<(String, &str, usize)> = members
            .iter()
            .map(|m| {
                let ty = match module.types[m.ty].inner {
                    naga::TypeInner::Scalar(naga::Scalar::U32) => "u32",
                    naga::TypeInner::Scalar(naga::Scalar::I32) => "i32",
                    naga::TypeInner::Scalar(naga::Scalar::F32) => "f32",
                    ref other => panic!("{}: member {:?} is {other:?}", k.name, m.name),
                };
                (m.name.clone().unwrap_or_default(), ty, m.offset as usize)
            })
            .collect();
        let want: Vec<(String, &str, usize)> = rust.fields.iter().map(|f| (f.name.to_string(), f.ty, f.offset)).collect();
        assert_eq!(got, want, "{}: WGSL Params vs {}", k.name, rust.name);
        assert_eq!(*span as usize, rust.size, "{}: WGSL Params size vs size_of::<{}>()", k.name, rust.name);
    }
    for p in params::ALL {
        assert!(used.contains(&p.name), "{} is the Params of no kernel", p.name);
    }
}

/// Every activation has its code in the shaders' `activate` switch (its numerics are tested in
/// tests/it/kernels.rs).
#[test]
fn activation_codes_reach_the_shaders() {
    let src = kernels::MATMUL_GPU.source;
    for (act, code) in
        [(Activation::QuickGelu, 1), (Activation::Gelu, 2), (Activation::Relu, 3), (Activation::Tanh, 4), (Activation::Sigmoid, 5)]
    {
        assert_eq!(act as u32, code);
        assert!(src.contains(&format!("case {code}u:")), "{act:?}: no `case {code}u:` in {}", kernels::MATMUL_GPU.name);
    }
}

// The preprocessor, on templates written here.

fn variant(defines: &[(&str, &str)]) -> Variant {
    Variant { name: "t".into(), template: "t.wgsl".into(), defines: defines.iter().map(|(n, v)| (n.to_string(), v.to_string())).collect() }
}

fn include(path: &str) -> Result<String, String> {
    match path {
        "common/a.wgsl" => Ok("fn a() -> u32 { return {{N}}u; }\n".into()),
        "common/loop.wgsl" => Ok("#include \"common/loop.wgsl\"\n".into()),
        _ => Err(format!("no file {path}")),
    }
}

/// The expansion without its first line (which names the template).
fn run(text: &str, defines: &[(&str, &str)]) -> Result<String, String> {
    expand(&variant(defines), text, &include).map(|s| s.split_once('\n').unwrap().1.to_string())
}

#[test]
fn preprocessor_conditionals() {
    let t = "#ifdef F16\nhalf\n#elif N > 2\nbig\n#else\nsmall\n#endif\n#ifndef F16\nnot f16\n#endif\n";
    assert_eq!(run(t, &[("F16", "1")]).unwrap(), "half\n");
    assert_eq!(run(t, &[("N", "3")]).unwrap(), "big\nnot f16\n");
    assert_eq!(run(t, &[("N", "2")]).unwrap(), "small\nnot f16\n");
    let nested = "#if A\n#if B\nab\n#else\na\n#endif\n#endif\n";
    assert_eq!(run(nested, &[("A", "1"), ("B", "0")]).unwrap(), "a\n");
    assert_eq!(run(nested, &[("A", "0"), ("B", "1")]).unwrap(), "");
}

#[test]
fn preprocessor_loops_and_expressions() {
    let t = "#define M 3\n#for i in 0..M\n#for j in i..2\nv{{i}}{{j}} = {{8 * i + j}}u; {{\"xyzw\"[j]}}\n#endfor\n#endfor\n";
    assert_eq!(run(t, &[]).unwrap(), "v00 = 0u; x\nv01 = 1u; y\nv11 = 9u; y\n");
    // C precedence, comparisons as 0/1, division and remainder, unary minus and not.
    let e = "{{1 + 2 * 3 - 4 / 2 % 3}} {{(1 + 2) * 3}} {{2 < 3 && 3 <= 3 || 0}} {{!(1 == 1)}} {{-7 / 2}} {{\"ab\" == \"ab\"}} {{0x10}}\n";
    assert_eq!(run(e, &[]).unwrap(), "5 9 1 0 -3 1 16\n");
    // A name alone substitutes its text as written; an expression its decimal value.
    assert_eq!(run("{{MATMUL_HAS_BIAS}} {{MATMUL_HAS_BIAS + 0}} {{ACT_QUICK_GELU}}\n", &[]).unwrap(), "0x100 256 1\n");
    assert_eq!(run("{{S}}\n", &[("S", "hello")]).unwrap(), "hello\n");
}

#[test]
fn preprocessor_includes_params_and_variants() {
    assert_eq!(run("#include \"common/a.wgsl\"\nx\n", &[("N", "7")]).unwrap(), "fn a() -> u32 { return 7u; }\nx\n");
    let s = run("#params CopyParams\n", &[]).unwrap();
    assert!(s.contains("struct Params {\n    n: u32, x_offset: u32, y_offset: u32, _p: u32,\n}\n"), "{s}");
    let vs = variants("mm.wgsl", "#variant mm\n#variant mm_f16 F16 TILE=64\nbody\n").unwrap();
    assert_eq!(
        vs[1],
        Variant {
            name: "mm_f16".into(),
            template: "mm.wgsl".into(),
            defines: vec![("F16".into(), "1".into()), ("TILE".into(), "64".into())]
        }
    );
    assert_eq!(
        variants("plain.wgsl", "body\n").unwrap(),
        vec![Variant { name: "plain".into(), template: "plain.wgsl".into(), defines: vec![] }]
    );
    // A define listing values declares a variant per combination, named through `{NAME}`.
    let names: Vec<String> = variants("mm.wgsl", "#variant mm_{W}_r{R} W=a|b R=8|16 X\n").unwrap().into_iter().map(|v| v.name).collect();
    assert_eq!(names, ["mm_a_r8", "mm_a_r16", "mm_b_r8", "mm_b_r16"]);
    let v = &variants("mm.wgsl", "#variant mm_r{R} R=8|16 X\n").unwrap()[1];
    assert_eq!(v.defines, vec![("R".to_string(), "16".to_string()), ("X".to_string(), "1".to_string())]);
    // `#variant` lines produce no text.
    assert_eq!(run("#variant t\nbody\n", &[]).unwrap(), "body\n");
}

#[test]
fn preprocessor_errors_name_file_line_and_problem() {
    let err = |t: &str| run(t, &[]).unwrap_err();
    for (template, want) in [
        ("a\n#if X\n#endif\n", "shaders/t.wgsl:2: unknown name `X`"),
        ("#if 1\nx\n", "shaders/t.wgsl:1: `#if` without `#endif`"),
        ("x\n#endif\n", "shaders/t.wgsl:2: `#endif` without an opening"),
        ("#for i in 0..2\n", "shaders/t.wgsl:1: `#for` without `#endfor`"),
        ("#for i 0..2\n#endfor\n", "`#for NAME in FROM..TO`"),
        ("#frobnicate\n", "shaders/t.wgsl:1: unknown directive `#frobnicate`"),
        ("x {{1 + }}\n", "shaders/t.wgsl:1: `1 +` ends too early"),
        ("x {{1\n", "`{{` without `}}`"),
        ("{{1 / 0}}\n", "division by zero"),
        ("{{\"ab\"[2]}}\n", "index 2 out of \"ab\""),
        ("#define A 1\n#define A 2\n", "shaders/t.wgsl:2: `A` is already defined"),
        ("#for i in 0..2\n#for i in 0..2\n#endfor\n#endfor\n", "`i` is already defined"),
        ("#params NoSuchParams\n", "no Params struct `NoSuchParams`"),
        ("#include \"common/nope.wgsl\"\n", "shaders/t.wgsl:1: no file common/nope.wgsl"),
        ("#include \"common/loop.wgsl\"\n", "nested more than 8 deep"),
        ("#if 1\n#variant t_x\n#endif\n", "`#variant` belongs at the top level"),
    ] {
        let e = err(template);
        assert!(e.contains(want), "{template:?}: got {e:?}, want it to contain {want:?}");
    }
    assert!(variants("mm.wgsl", "#variant other\n").unwrap_err().contains("must be lower_snake_case and start with `mm`"));
    assert!(variants("mm.wgsl", "#variant mm\n#variant mm\n").unwrap_err().contains("declared twice"));
    // A listed define without `{NAME}` in the variant name would declare one name twice.
    assert!(variants("mm.wgsl", "#variant mm R=8|16\n").unwrap_err().contains("declared twice"));
    assert!(variants("mm.wgsl", "#variant mm R=8|\n").unwrap_err().contains("bad or repeated define"));
    assert!(expand(&variant(&[("MATMUL_HAS_BIAS", "1")]), "x\n", &include).unwrap_err().contains("redefines `MATMUL_HAS_BIAS`"));
}

/// Every matmul variant is what `matmul_kernel` returns for the key its defines declare, and the
/// build rejects two variants with one key: selection by key reaches every kernel.
#[test]
fn every_matmul_variant_is_found_by_its_key() {
    use robouniview::internals::ops::matmul::{Family, MatmulKey, RowClass, WeightLayout};
    let families = [
        ("naive", Family::Naive),
        ("cpu_tiles", Family::CpuTiles),
        ("cpu_gemv", Family::CpuGemv),
        ("gpu_tiles64", Family::GpuTiles64),
        ("gpu_tiles", Family::GpuTiles),
        ("gpu_tiles_f16", Family::GpuTilesF16),
        ("gpu_gemv", Family::GpuGemv),
        ("gpu_coop", Family::GpuCoop),
        ("gpu_coop16", Family::GpuCoop16),
    ];
    let layouts =
        [WeightLayout::F32Rows, WeightLayout::F32Panels, WeightLayout::F16Panels, WeightLayout::F32Texture, WeightLayout::F16Texture];
    let mut found = 0;
    for g in generate_all(&shaders()).unwrap().iter().filter(|g| g.variant.template.starts_with("matmul_")) {
        let get = |n: &str| g.variant.defines.iter().find(|(d, _)| d == n).map(|(_, v)| v.as_str());
        let family = families.iter().find(|(n, _)| Some(*n) == get("FAMILY")).unwrap_or_else(|| panic!("{}: FAMILY", g.variant.name)).1;
        let rows = match get("MAX_ROWS") {
            Some("8") => vec![RowClass::Rows8],
            Some("16") => vec![RowClass::Rows16],
            Some("32") => vec![RowClass::Rows32],
            None => vec![RowClass::Rows8, RowClass::Rows16, RowClass::Rows32],
            Some(r) => panic!("{}: MAX_ROWS={r}", g.variant.name),
        };
        for rows in rows {
            let key = MatmulKey {
                family,
                weights: layouts[get("W").unwrap().parse::<usize>().unwrap()],
                x_texture: get("XT") == Some("1"),
                lstm: get("LSTM") == Some("1"),
                rows,
            };
            let k = kernels::matmul_kernel(key).unwrap_or_else(|| panic!("{}: no kernel for its key {key:?}", g.variant.name));
            assert_eq!(k.name, g.variant.name, "{key:?}");
            found += 1;
        }
    }
    assert!(found > 50, "{found} matmul keys");
    let none = MatmulKey { family: Family::GpuCoop, weights: WeightLayout::F32Rows, x_texture: false, lstm: false, rows: RowClass::Rows8 };
    assert!(kernels::matmul_kernel(none).is_none());
}
