//! Benchmark worker for scripts/bench.py (docs/BENCHMARKS.md): times the Rust runtime on a
//! DAP-Pose export, one task at a time, on request, so that the harness can interleave it
//! with the PyTorch and ONNX Runtime workers on a shared machine.
//!
//! ```text
//! cargo run --release -p dap-runtime --example bench -- MODEL.safetensors INPUTS.safetensors
//! ```
//!
//! INPUTS holds `images` (1, S, 3, H, W), `imu` (1, N, J, L, 6), `gnss` (1, N, 4) (VIG) and
//! `imu_valid` (1, N, J) U8/BOOL. The rayon pool has RAYON_NUM_THREADS threads (or
//! `--threads T`); `--precision bf16` loads the model for the bf16 kernels (refused with
//! an error on a CPU without AVX512-BF16). Protocol: one command per stdin line, one JSON object per stdout line:
//!
//! - `info`: load time, config name, thread count, tasks, RSS, whether the AVX-512 kernel
//!   runs, the precision and bf16 kernel, the CPU model and flags
//! - `run TASK REPS`: wall seconds of each of REPS runs of TASK (see `TASKS`), and the CPU
//!   seconds all threads of the process used during each
//! - `sgemm N REPS`: best GFLOP/s of an N x N x N product: own fp32 kernel, own bf16 kernel
//!   (bf16 operands, fp32 accumulation; when the CPU has one) and the gemm crate
//! - `pose`: the window forward's pose (parity check against the other runtimes)
//! - `rss`: VmHWM / VmRSS in KiB
//! - `quit`
//!
//! The stream step is what a stream runtime computes per new frame with cached features of
//! the older pairs: the new visual pair, the new pair's J IMU candidate windows, GNSS over
//! the window, both DTA heads for the new pair, BCF and the decoder over the window.

use std::io::{BufRead, Write};
use std::time::Instant;

use dap_runtime::model::dta::gather_candidates;
use dap_runtime::model::{DapPose, Window};
use dap_runtime::ops::gemm::{self as sgemm, bf16, Precision};
use dap_runtime::{Tensor, Weights};
use serde_json::json;

const TASKS: &[&str] = &[
    "window",
    "step",
    "visual_pair",
    "visual_window",
    "inertial_pair",
    "inertial_window",
    "gnss",
    "dta_pair",
    "dta_window",
    "bcf",
    "decoder",
];

struct Inputs {
    images: Tensor,
    imu: Tensor,
    gnss: Option<Tensor>,
    valid: Vec<bool>,
}

/// Features of one window forward, the stream step's cache.
struct Cache {
    f_v: Tensor,
    f_i: Tensor,
    f_g: Option<Tensor>,
    align_v: Tensor,
    align_g: Tensor,
    /// (1, N, L, 6) the raw IMU window of each pair's V-I candidate.
    imu_sel: Tensor,
    fused: Tensor,
}

struct Bench {
    model: DapPose,
    inp: Inputs,
    cache: Cache,
    n: usize,
    j: usize,
}

fn die(msg: impl std::fmt::Display) -> ! {
    eprintln!("bench: {msg}");
    std::process::exit(1);
}

/// Pairs `start..start+len` of a (1, N, ...) tensor.
fn pairs(t: &Tensor, start: usize, len: usize) -> Tensor {
    t.narrow(1, start, len).unwrap_or_else(|e| die(e))
}

/// The (1, N, ...) window of `old` without its first pair, followed by `new` (1, 1, ...).
fn slide(old: &Tensor, new: &Tensor) -> Tensor {
    let n = old.shape()[1];
    Tensor::cat(&[&pairs(old, 1, n - 1), new], 1).unwrap_or_else(|e| die(e))
}

impl Bench {
    fn frame(&self, s: usize) -> Tensor {
        let sh = self.inp.images.shape();
        let plane = 3 * sh[3] * sh[4];
        Tensor::new(self.inp.images.data()[s * plane..(s + 1) * plane].to_vec(), &[3, sh[3], sh[4]]).unwrap()
    }

    fn valid_pair(&self, k: usize) -> Vec<bool> {
        self.inp.valid[k * self.j..(k + 1) * self.j].to_vec()
    }

    fn window(&self) -> Tensor {
        let out = self.model.forward(&self.inp.images, &self.inp.imu, self.inp.gnss.as_ref(), Some(&self.inp.valid)).unwrap_or_else(|e| die(e));
        out.pose
    }

    /// One stream step for the newest pair (N-1), the older pairs' features cached.
    fn step(&self) -> Tensor {
        let m = &self.model;
        let k = self.n - 1;
        let d_v = m.visual.feature_dim();
        let f_v_new = m.encode_visual_pair(&self.frame(k), &self.frame(k + 1)).unwrap().reshape(&[1, 1, d_v]).unwrap();
        let imu_new = pairs(&self.inp.imu, k, 1); // (1, 1, J, L, 6)
        let f_i_new = m.encode_inertial(&imu_new).unwrap();
        let f_g = self.inp.gnss.as_ref().map(|g| m.encode_gnss(g).unwrap());
        let f_g_new = f_g.as_ref().map(|g| pairs(g, k, 1));
        let valid = self.valid_pair(k);
        // a rotation-scored DTA compares against the candidates' gyro (None otherwise)
        let rotvecs = m.dta_rotvecs(&imu_new, None).unwrap();
        let al = m.align(&f_v_new, &f_i_new, f_g_new.as_ref(), Some(&valid), rotvecs.as_deref()).unwrap();
        let f_v = slide(&self.cache.f_v, &f_v_new);
        let align_v = slide(&self.cache.align_v, &al.align_v);
        let align_g = slide(&self.cache.align_g, al.align_g_or_v());
        let w = self.window_inputs(&f_v, &align_v, &align_g, f_g.as_ref());
        let bcf = m.fuse(&w).unwrap();
        m.decode(&w, &bcf.fused).unwrap()
    }

    fn window_inputs<'a>(&'a self, f_v: &'a Tensor, align_v: &'a Tensor, align_g: &'a Tensor, f_g: Option<&'a Tensor>) -> Window<'a> {
        let gnss = if self.model.has_gnss() { self.inp.gnss.as_ref() } else { None };
        Window { visual: f_v, gnss_features: f_g, align_v, align_g, imu: &self.cache.imu_sel, gnss, pair_dt: None, gnss_cam: None, gnss_cam_log_var: None }
    }

    fn run(&self, task: &str) {
        let m = &self.model;
        let c = &self.cache;
        let k = self.n - 1;
        match task {
            "window" => {
                self.window();
            }
            "step" => {
                self.step();
            }
            "visual_pair" => {
                m.encode_visual_pair(&self.frame(k), &self.frame(k + 1)).unwrap();
            }
            "visual_window" => {
                m.encode_visual(&self.inp.images).unwrap();
            }
            "inertial_pair" => {
                m.encode_inertial(&pairs(&self.inp.imu, k, 1)).unwrap();
            }
            "inertial_window" => {
                m.encode_inertial(&self.inp.imu).unwrap();
            }
            "gnss" => {
                if let Some(g) = &self.inp.gnss {
                    m.encode_gnss(g).unwrap();
                }
            }
            "dta_pair" => {
                let valid = self.valid_pair(k);
                let f_g = c.f_g.as_ref().map(|g| pairs(g, k, 1));
                let rotvecs = m.dta_rotvecs(&pairs(&self.inp.imu, k, 1), None).unwrap();
                m.align(&pairs(&c.f_v, k, 1), &pairs(&c.f_i, k, 1), f_g.as_ref(), Some(&valid), rotvecs.as_deref()).unwrap();
            }
            "dta_window" => {
                let rotvecs = m.dta_rotvecs(&self.inp.imu, None).unwrap();
                m.align(&c.f_v, &c.f_i, c.f_g.as_ref(), Some(&self.inp.valid), rotvecs.as_deref()).unwrap();
            }
            "bcf" => {
                m.fuse(&self.window_inputs(&c.f_v, &c.align_v, &c.align_g, c.f_g.as_ref())).unwrap();
            }
            "decoder" => {
                m.decode(&self.window_inputs(&c.f_v, &c.align_v, &c.align_g, c.f_g.as_ref()), &c.fused).unwrap();
            }
            other => die(format!("unknown task {other:?}")),
        }
    }
}

/// CPU seconds used so far by every thread of this process (schedstat: nanoseconds).
fn cpu_seconds() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return 0.0 };
    dir.filter_map(|e| e.ok())
        .filter_map(|e| std::fs::read_to_string(e.path().join("schedstat")).ok())
        .filter_map(|t| t.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()))
        .sum::<u64>() as f64
        * 1e-9
}

fn status_kib(key: &str) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn rss() -> serde_json::Value {
    json!({"vm_hwm_kib": status_kib("VmHWM:"), "vm_rss_kib": status_kib("VmRSS:")})
}

/// Best-of-`reps` GFLOP/s of an n^3 product: the runtime's own AVX-512 kernel (when
/// available) and the gemm crate, both on the global rayon pool.
fn sgemm_peak(n: usize, reps: usize) -> serde_json::Value {
    let a: Vec<f32> = (0..n * n).map(|i| ((i * 7) % 13) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..n * n).map(|i| ((i * 5) % 11) as f32 * 0.01).collect();
    let mut c = vec![0.0f32; n * n];
    let flops = 2.0 * (n as f64).powi(3);
    let time = |f: &mut dyn FnMut()| {
        f();
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::MAX, f64::min)
    };
    let crate_s = time(&mut || {
        // the gemm crate, as the runtime called it before its own kernel (and still does
        // without AVX-512)
        unsafe {
            gemm::gemm(
                n,
                n,
                n,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                n as isize,
                b.as_ptr(),
                1,
                n as isize,
                1.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(rayon::current_num_threads()),
            )
        }
    });
    let own = sgemm::enabled().then(|| {
        let pa = sgemm::PackedLhs::new(&a, n, n);
        time(&mut || unsafe {
            sgemm::gemm(
                n,
                n,
                n,
                sgemm::Lhs::Packed(&pa),
                sgemm::Rhs::RowMajor { data: &b, ldb: n },
                sgemm::Out::matrix(c.as_mut_ptr(), n),
                &sgemm::Epilogue::default(),
                true,
            )
        })
    });
    let own_bf16 = (sgemm::enabled() && bf16::kernel().is_some()).then(|| {
        let pa = bf16::PackedLhsBf16::new(&a, n, n);
        time(&mut || unsafe {
            sgemm::gemm(
                n,
                n,
                n,
                sgemm::Lhs::PackedBf16(&pa),
                sgemm::Rhs::RowMajor { data: &b, ldb: n },
                sgemm::Out::matrix(c.as_mut_ptr(), n),
                &sgemm::Epilogue::default(),
                true,
            )
        })
    });
    json!({
        "n": n,
        "gemm_crate_gflops": flops / crate_s / 1e9,
        "own_avx512_gflops": own.map(|s| flops / s / 1e9),
        "own_bf16_gflops": own_bf16.map(|s| flops / s / 1e9),
        "bf16_kernel": bf16::kernel().map(|k| k.name()),
    })
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    if let Some(i) = args.iter().position(|a| a == "--threads") {
        let t: usize = args.get(i + 1).and_then(|v| v.parse().ok()).unwrap_or_else(|| die("--threads needs a number"));
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global().unwrap_or_else(|e| die(e));
        args.drain(i..i + 2);
    }
    let mut precision = Precision::Fp32;
    if let Some(i) = args.iter().position(|a| a == "--precision") {
        precision = Precision::parse(args.get(i + 1).map_or("", |s| s.as_str())).unwrap_or_else(|e| die(e));
        args.drain(i..i + 2);
    }
    let [model_path, inputs_path] = args.as_slice() else {
        die("usage: bench MODEL.safetensors INPUTS.safetensors [--threads T] [--precision fp32|bf16]");
    };
    let t0 = Instant::now();
    let model = sgemm::with_precision(precision, || DapPose::load(model_path)).unwrap_or_else(|e| die(e));
    let load_s = t0.elapsed().as_secs_f64();
    let rss_after_load = rss();
    let w = Weights::open_any(inputs_path).unwrap_or_else(|e| die(e));
    let images = w.get_any("images").unwrap_or_else(|e| die(e));
    let imu = w.get_any("imu").unwrap_or_else(|e| die(e));
    let gnss = w.contains("gnss").then(|| w.get_any("gnss").unwrap_or_else(|e| die(e)));
    let (valid, _) = w.get_bool("imu_valid").unwrap_or_else(|e| die(e));
    let (n, j) = (imu.shape()[1], imu.shape()[2]);
    let inp = Inputs { images, imu, gnss, valid };
    let out = model.forward(&inp.images, &inp.imu, inp.gnss.as_ref(), Some(&inp.valid)).unwrap_or_else(|e| die(e));
    // the shift-0 candidate without DTA (index 0 when only that one is given)
    let shift0 = vec![if j == 1 { 0 } else { model.config.zero_shift_index() }; inp.imu.shape()[0] * n];
    let imu_sel = gather_candidates(&inp.imu, out.shift_v().unwrap_or(&shift0)).unwrap_or_else(|e| die(e));
    let cache = Cache {
        f_v: out.visual.clone(),
        f_i: out.inertial.clone(),
        f_g: out.gnss.clone(),
        align_v: out.alignment.align_v.clone(),
        align_g: out.alignment.align_g_or_v().clone(),
        imu_sel,
        fused: out.bcf.fused.clone(),
    };
    let bench = Bench { model, inp, cache, n, j };

    let stdin = std::io::stdin();
    let mut stdout = std::io::stdout().lock();
    for line in stdin.lock().lines() {
        let line = line.unwrap_or_else(|e| die(e));
        let parts: Vec<&str> = line.split_whitespace().collect();
        let reply = match parts.as_slice() {
            ["info"] => json!({
                "runtime": "rust",
                "config": bench.model.config.name,
                "load_s": load_s,
                "threads": rayon::current_num_threads(),
                "avx512_kernel": sgemm::enabled(),
                "precision": precision.name(),
                "bf16_kernel": bf16::kernel().map(|k| k.name()),
                "cpu": bf16::cpu_summary(),
                "tasks": TASKS,
                "rss_after_load": rss_after_load,
            }),
            ["run", task, reps] => {
                let reps: usize = reps.parse().unwrap_or(1);
                let mut cpu = Vec::with_capacity(reps);
                let times: Vec<f64> = (0..reps)
                    .map(|_| {
                        let c = cpu_seconds();
                        let t = Instant::now();
                        bench.run(task);
                        let dt = t.elapsed().as_secs_f64();
                        cpu.push(cpu_seconds() - c);
                        dt
                    })
                    .collect();
                json!({"task": task, "times": times, "cpu": cpu})
            }
            ["sgemm", n, reps] => sgemm_peak(n.parse().unwrap_or(2048), reps.parse().unwrap_or(5)),
            ["layers", reps] => {
                // the visual encoder of the window layer by layer (best of REPS, ms)
                let v = &bench.model.visual;
                let layers = [&v.conv1, &v.conv2, &v.conv3, &v.conv3_1, &v.conv4, &v.conv4_1, &v.conv5, &v.conv5_1, &v.conv6];
                let sh = bench.inp.images.shape().to_vec();
                let (s, h, w) = (sh[1], sh[3], sh[4]);
                let mut pairs = Vec::new();
                for k in 0..s - 1 {
                    pairs.extend(bench.inp.images.data()[k * 3 * h * w..(k + 2) * 3 * h * w].iter().map(|x| x - 0.5));
                }
                let mut x = Tensor::new(pairs, &[s - 1, 6, h, w]).unwrap();
                let mut ms = Vec::new();
                for conv in layers {
                    let mut best = f64::MAX;
                    let mut y = None;
                    for _ in 0..reps.parse().unwrap_or(3) {
                        let t = Instant::now();
                        y = Some(conv.forward(&x).unwrap());
                        best = best.min(t.elapsed().as_secs_f64());
                    }
                    ms.push(best * 1e3);
                    x = y.unwrap();
                }
                json!({"layers_ms": ms})
            }
            ["pose"] => json!({"window": bench.window().data(), "step": bench.step().data()}),
            ["rss"] => rss(),
            ["quit"] => break,
            _ => json!({"error": format!("unknown command {line:?}")}),
        };
        writeln!(stdout, "{reply}").and_then(|_| stdout.flush()).unwrap_or_else(|e| die(e));
    }
}
