use burn::tensor::{Device, Distribution, Tensor};
use std::time::Instant;
fn t(name: &str, flop: f64, n: usize, mut f: impl FnMut()) {
    for _ in 0..3 {
        f();
    }
    let s = Instant::now();
    for _ in 0..n {
        f();
    }
    let dt = s.elapsed().as_secs_f64() / n as f64;
    println!("{name}: {:.3} ms {:.0} GFLOP/s", dt * 1e3, flop / dt / 1e9);
}
fn main() {
    subgoal::nn::device::tune_host_allocator();
    let d = Device::flex();
    let x = Tensor::<3>::random([1, 7680, 256], Distribution::Default, &d);
    let w = Tensor::<3>::random([2, 256, 256], Distribution::Default, &d);
    let g = Tensor::<3>::random([2, 7680, 256], Distribution::Default, &d);
    let f = 2.0 * 7680.0 * 256.0 * 256.0 * 2.0;
    t("fwd [1,7680,256]x[2,256,256]", f, 20, || {
        let _ = x.clone().matmul(w.clone()).into_data();
    });
    t("xT g [2,256,7680]x[2,7680,256]", f, 20, || {
        let _ = g.clone().swap_dims(1, 2).matmul(g.clone()).into_data();
    });
    t("g wT [2,7680,256]x[2,256,256]T", f, 20, || {
        let _ = g.clone().matmul(w.clone().swap_dims(1, 2)).into_data();
    });
    let x2 = Tensor::<2>::random([15360, 256], Distribution::Default, &d);
    let w2 = Tensor::<2>::random([256, 256], Distribution::Default, &d);
    t("2d [15360,256]x[256,256]", f, 20, || {
        let _ = x2.clone().matmul(w2.clone()).into_data();
    });
    let xe = Tensor::<3>::random([2, 7680, 256], Distribution::Default, &d);
    t("fwd [2,7680,256]x[2,256,256]", f, 20, || {
        let _ = xe.clone().matmul(w.clone()).into_data();
    });
}
