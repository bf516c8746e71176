//! Per-frame cost of the preprocessing kernels on a TUM-sized frame (640x480 RGB -> 536x400),
//! next to a baseline measured in the same run: `image::imageops::resize` with the `Triangle`
//! (bilinear) filter. Run: `cargo bench -p hislam-image --bench preprocess`.

use std::hint::black_box;
use std::time::Instant;

use hislam_image::{
    Distortion, Intrinsics, RES_PIXELS, UndistortMap, resize_bilinear_u8, target_size,
};

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (w, h) = (640usize, 480usize);
    let src: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let (dw, dh) = target_size(w, h, RES_PIXELS)?;
    let k = Intrinsics {
        fx: 517.306408,
        fy: 516.469215,
        cx: 318.643040,
        cy: 255.313989,
    };
    let d = Distortion::from_coeffs(&[0.262383, -0.953104, -0.005358, 0.002628, 1.163314])?;
    let reps = 30;
    let map_ms = median_ms(5, || {
        black_box(UndistortMap::new(k, &d, w, h).ok());
    });
    let map = UndistortMap::new(k, &d, w, h)?;
    let und_ms = median_ms(reps, || {
        black_box(map.apply_u8(&src, 3).ok());
    });
    let ours_ms = median_ms(reps, || {
        black_box(resize_bilinear_u8(&src, w, h, 3, dw, dh).ok());
    });
    let img = image::RgbImage::from_raw(w as u32, h as u32, src.clone()).ok_or("buffer size")?;
    let base_ms = median_ms(reps, || {
        black_box(image::imageops::resize(
            &img,
            dw as u32,
            dh as u32,
            image::imageops::FilterType::Triangle,
        ));
    });
    println!("preprocess kernels, {w}x{h} RGB -> {dw}x{dh}, median of {reps} runs:");
    println!("  undistort map build (once per camera): {map_ms:8.3} ms");
    println!("  undistort apply (hislam-image):        {und_ms:8.3} ms");
    println!("  bilinear resize (hislam-image):        {ours_ms:8.3} ms");
    println!("  bilinear resize (image 0.25 Triangle): {base_ms:8.3} ms   <- baseline");
    Ok(())
}
