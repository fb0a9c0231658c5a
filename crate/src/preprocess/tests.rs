use super::*;
use proptest::prelude::*;

fn rgb888(w: usize, h: usize, seed: u32) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 13) as u8)
        .collect()
}

fn depth_f32(w: usize, h: usize, seed: u32) -> Vec<f32> {
    (0..w * h)
        .map(|i| 0.4 + ((i as u32 * 7 + seed) % 1000) as f32 * 1.3e-3)
        .collect()
}

fn le_bytes(d: &[f32]) -> Vec<u8> {
    d.iter().flat_map(|v| v.to_le_bytes()).collect()
}

const Q: QuantParams = QuantParams::new(2.0 / 255.0, -1);

#[test]
fn windows_centre_clamp_and_fit() {
    // The dataset crop: centred on (row, col) and clamped (the tool's crop_origin cases).
    let at = |row, col, size| {
        Crop::CentredOn { row, col }
            .window(size, size, 640, 480)
            .map(|w| (w.top, w.left))
    };
    assert_eq!(at(305, 325, 224), Ok((193, 213)));
    assert_eq!(at(50, 600, 224), Ok((0, 416)));
    assert_eq!(at(470, 10, 224), Ok((256, 0)));
    assert_eq!(at(-5_000_000_000, i64::MAX, 224), Ok((0, 416)));
    // A live frame: the image centre (DESIGN 4).
    let w = Crop::Centre.window(224, 224, 640, 480).unwrap();
    assert_eq!((w.top, w.left, w.height, w.width), (128, 208, 224, 224));
    // Larger than the frame, or placed outside it.
    assert!(matches!(
        Crop::Centre.window(481, 481, 640, 480),
        Err(PreprocessError::CropOutside { .. })
    ));
    assert!(matches!(
        Crop::At { top: 257, left: 0 }.window(224, 224, 640, 480),
        Err(PreprocessError::CropOutside { top: 257, .. })
    ));
    assert!(matches!(
        Crop::At {
            top: 0,
            left: usize::MAX
        }
        .window(224, 224, 640, 480),
        Err(PreprocessError::CropOutside { .. })
    ));
    assert_eq!(
        Crop::At {
            top: 256,
            left: 416
        }
        .window(224, 224, 640, 480),
        Ok(Window {
            top: 256,
            left: 416,
            height: 224,
            width: 224
        })
    );
}

#[test]
fn rgb565_widens_by_bit_replication() {
    assert_eq!(rgb565(0x0000), [0, 0, 0]);
    assert_eq!(rgb565(0xffff), [255, 255, 255]);
    assert_eq!(rgb565(0xf800), [255, 0, 0]);
    assert_eq!(rgb565(0x07e0), [0, 255, 0]);
    assert_eq!(rgb565(0x001f), [0, 0, 255]);
    // r5 = 0b10000 -> 0b10000_100; g6 = 0b100000 -> 0b100000_10.
    assert_eq!(rgb565(0x8400), [0x84, 0x82, 0]);
    // Both byte orders read the same pixel.
    let le = 0x8410u16.to_le_bytes();
    let be = 0x8410u16.to_be_bytes();
    let a = ColourImage::new(&le, 1, 1, ColourFormat::Rgb565Le).unwrap();
    let b = ColourImage::new(&be, 1, 1, ColourFormat::Rgb565Be).unwrap();
    assert_eq!(a.rgb(0, 0), b.rgb(0, 0));
    assert_eq!(a.rgb(0, 0), rgb565(0x8410));
}

#[test]
fn layouts_are_checked_once() {
    let buf = [0u8; 3 * 4 * 2];
    assert!(ColourImage::new(&buf, 4, 2, ColourFormat::Rgb888).is_ok());
    assert_eq!(
        ColourImage::new(&buf[..23], 4, 2, ColourFormat::Rgb888),
        Err(PreprocessError::BufferTooShort {
            what: ImageKind::Colour,
            needed: 24,
            found: 23
        })
    );
    assert_eq!(
        ColourImage::with_stride(&buf, 4, 2, 11, ColourFormat::Rgb888),
        Err(PreprocessError::StrideTooSmall {
            what: ImageKind::Colour,
            stride: 11,
            min: 12
        })
    );
    // A padded stride: the last row needs no padding.
    assert!(ColourImage::with_stride(&buf[..12 + 12], 4, 2, 12, ColourFormat::Rgb888).is_ok());
    assert!(ColourImage::with_stride(&buf, 4, 2, 13, ColourFormat::Rgb888).is_err());
    assert_eq!(
        ColourImage::new(&buf, 0, 2, ColourFormat::Rgb888),
        Err(PreprocessError::EmptyImage {
            what: ImageKind::Colour
        })
    );
    assert!(
        ColourImage::with_stride(&buf, usize::MAX, 2, usize::MAX, ColourFormat::Rgb888).is_err()
    );
    assert!(DepthImage::with_stride(&buf, 2, usize::MAX, 8, DepthFormat::F32Le).is_err());
    // A width whose row overflows: `new` computed `width * bytes per pixel` unchecked (a
    // panic with overflow checks) before the layout check; now a typed error.
    for (width, bpp) in [(usize::MAX, 3usize), (usize::MAX / 2, 3)] {
        assert_eq!(
            ColourImage::new(&buf, width, 2, ColourFormat::Rgb888),
            Err(PreprocessError::RowTooLong {
                what: ImageKind::Colour,
                width,
                bytes_per_pixel: bpp
            })
        );
    }
    assert_eq!(
        ColourImage::new(&buf, usize::MAX / 2 + 1, 1, ColourFormat::Rgb565Le),
        Err(PreprocessError::RowTooLong {
            what: ImageKind::Colour,
            width: usize::MAX / 2 + 1,
            bytes_per_pixel: 2
        })
    );
    for (format, bpp) in [
        (DepthFormat::F32Le, 4usize),
        (
            DepthFormat::Z16Le {
                metres_per_unit: 0.001,
            },
            2,
        ),
    ] {
        let width = usize::MAX / 2 + 1;
        let e = DepthImage::new(&buf, width, 1, format).unwrap_err();
        assert_eq!(
            e,
            PreprocessError::RowTooLong {
                what: ImageKind::Depth,
                width,
                bytes_per_pixel: bpp
            }
        );
        assert!(std::format!("{e}").contains("do not fit"), "{e}");
    }
    for s in [0.0, -0.001, f32::NAN, f32::INFINITY, 1e35] {
        assert_eq!(
            DepthImage::new(&buf, 2, 2, DepthFormat::Z16Le { metres_per_unit: s }),
            Err(PreprocessError::DepthScale),
            "scale {s}"
        );
    }
}

#[test]
fn missing_images_channels_and_sizes() {
    let c = rgb888(8, 8, 1);
    let d = le_bytes(&depth_f32(8, 8, 1));
    let d6 = le_bytes(&depth_f32(8, 6, 1));
    let colour = ColourImage::new(&c, 8, 8, ColourFormat::Rgb888).unwrap();
    let depth = DepthImage::new(&d, 8, 8, DepthFormat::F32Le).unwrap();
    let depth6 = DepthImage::new(&d6, 8, 6, DepthFormat::F32Le).unwrap();
    let mut out = [0i8; 4 * 4 * 4];
    let only_c = Frame {
        colour: Some(colour),
        depth: None,
    };
    assert_eq!(
        to_int8(&only_c, Crop::Centre, Shape::new(4, 4, 4), Q, &mut out),
        Err(PreprocessError::MissingImage {
            what: ImageKind::Depth
        })
    );
    let mut o3 = [0i8; 3 * 16];
    assert!(to_int8(&only_c, Crop::Centre, Shape::new(3, 4, 4), Q, &mut o3).is_ok());
    let mut o2 = [0i8; 2 * 16];
    assert_eq!(
        to_int8(&only_c, Crop::Centre, Shape::new(2, 4, 4), Q, &mut o2),
        Err(PreprocessError::Channels { channels: 2 })
    );
    let mismatched = Frame {
        colour: Some(colour),
        depth: Some(depth6),
    };
    assert!(matches!(
        to_int8(&mismatched, Crop::Centre, Shape::new(4, 4, 4), Q, &mut out),
        Err(PreprocessError::SizeMismatch { .. })
    ));
    let both = Frame {
        colour: Some(colour),
        depth: Some(depth),
    };
    assert_eq!(
        to_int8(&both, Crop::Centre, Shape::new(4, 4, 4), Q, &mut out[..63]),
        Err(PreprocessError::OutputLength {
            needed: 64,
            found: 63
        })
    );
    for q in [
        QuantParams::new(0.0, 0),
        QuantParams::new(f32::NAN, 0),
        QuantParams::new(1.0, 128),
    ] {
        assert_eq!(
            to_int8(&both, Crop::Centre, Shape::new(4, 4, 4), q, &mut out),
            Err(PreprocessError::InputQuant)
        );
    }
    assert!(matches!(
        to_int8(
            &both,
            Crop::Centre,
            Shape::new(4, 9, 4),
            Q,
            &mut [0i8; 4 * 9 * 4]
        ),
        Err(PreprocessError::CropOutside { .. })
    ));
}

#[test]
fn invalid_depth_is_left_out_and_set_to_the_mean() {
    // 2 x 2 window: readings 1.0, NaN, 2.0, inf -> mean 1.5; invalid pixels become 0.
    let d = le_bytes(&[1.0, f32::NAN, 2.0, f32::INFINITY]);
    let frame = Frame {
        colour: None,
        depth: Some(DepthImage::new(&d, 2, 2, DepthFormat::F32Le).unwrap()),
    };
    let mut out = [9f32; 4];
    to_f32(&frame, Crop::Centre, Shape::new(1, 2, 2), &mut out).unwrap();
    assert_eq!(out, [-0.5, 0.0, 0.5, 0.0]);
    // The same frame as z16 millimetres with zeros: 1000, 0, 2000, 0.
    let z: Vec<u8> = [1000u16, 0, 2000, 0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let zf = Frame {
        colour: None,
        depth: Some(
            DepthImage::new(
                &z,
                2,
                2,
                DepthFormat::Z16Le {
                    metres_per_unit: 0.001,
                },
            )
            .unwrap(),
        ),
    };
    let mut zo = [9f32; 4];
    to_f32(&zf, Crop::Centre, Shape::new(1, 2, 2), &mut zo).unwrap();
    assert_eq!(zo, [-0.5, 0.0, 0.5, 0.0]);
    // No reading at all in the window.
    let none = le_bytes(&[f32::NAN; 4]);
    let nf = Frame {
        colour: None,
        depth: Some(DepthImage::new(&none, 2, 2, DepthFormat::F32Le).unwrap()),
    };
    assert_eq!(
        to_int8(&nf, Crop::Centre, Shape::new(1, 2, 2), Q, &mut [0i8; 4]),
        Err(PreprocessError::NoValidDepth)
    );
    // Readings whose sum overflows f32: the mean is not finite, a typed error.
    let big = le_bytes(&[3e38, 3e38, 3e38, 3e38]);
    let bf = Frame {
        colour: None,
        depth: Some(DepthImage::new(&big, 2, 2, DepthFormat::F32Le).unwrap()),
    };
    assert_eq!(
        to_int8(&bf, Crop::Centre, Shape::new(1, 2, 2), Q, &mut [0i8; 4]),
        Err(PreprocessError::DepthOutOfRange)
    );
}

/// The plain formula, value by value, written independently of the module (except for the
/// pairwise sum, tested in `crate::pairwise`).
#[allow(clippy::too_many_arguments)]
fn reference_chw(
    rgb: &[u8],
    depth: &[f32],
    fw: usize,
    top: usize,
    left: usize,
    h: usize,
    w: usize,
    channels: usize,
) -> Vec<f32> {
    let mut out = Vec::new();
    if channels != 3 {
        let vals: Vec<f32> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (y, x)))
            .map(|(y, x)| depth[(top + y) * fw + left + x])
            .collect();
        let finite: Vec<f32> = vals.iter().copied().filter(|v| v.is_finite()).collect();
        let mean = if finite.len() == vals.len() {
            let mut acc = 0f32;
            for c in vals.chunks(NUMPY_BUFSIZE) {
                acc += crate::pairwise::numpy_pairwise_sum(c);
            }
            acc / vals.len() as f32
        } else {
            (finite.iter().map(|&v| v as f64).sum::<f64>() / finite.len() as f64) as f32
        };
        out.extend(vals.iter().map(|&v| {
            if v.is_finite() {
                (v - mean).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        }));
    }
    if channels != 1 {
        let hwc: Vec<f32> = (0..h)
            .flat_map(|y| (0..w * 3).map(move |k| (y, k)))
            .map(|(y, k)| rgb[((top + y) * fw + left) * 3 + k] as f32 / 255.0)
            .collect();
        let mean = crate::pairwise::numpy_pairwise_sum(&hwc) / hwc.len() as f32;
        for ch in 0..3 {
            out.extend(hwc.chunks_exact(3).map(|p| p[ch] - mean));
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Every channel set, crop placement and stride: `to_f32` equals the plain formula to the
    /// bit, and `to_int8` (`to_int16`) equals its quantization byte for byte (value for value).
    #[test]
    fn int8_is_the_quantized_f32_and_f32_is_the_formula(
        fw in 4usize..40, fh in 4usize..40, seed in 0u32..1000, channels in prop::sample::select(vec![1usize, 3, 4]),
        hw in (1usize..40, 1usize..40), pad in 0usize..5, nan_every in prop::sample::select(vec![0usize, 3, 17]),
        at in (0usize..40, 0usize..40), centred in any::<bool>(),
    ) {
        let (h, w) = (hw.0.min(fh), hw.1.min(fw));
        let rgb = rgb888(fw, fh, seed);
        let mut depth = depth_f32(fw, fh, seed);
        if nan_every > 0 {
            for v in depth.iter_mut().step_by(nan_every) { *v = f32::NAN; }
        }
        // Padded strides: copy rows into wider buffers.
        let pad_rows = |src: &[u8], row: usize, pad: usize| -> Vec<u8> {
            src.chunks(row).flat_map(|r| r.iter().copied().chain(core::iter::repeat_n(0xee, pad))).collect()
        };
        let c_buf = pad_rows(&rgb, fw * 3, pad);
        let d_buf = pad_rows(&le_bytes(&depth), fw * 4, pad);
        let frame = Frame {
            colour: Some(ColourImage::with_stride(&c_buf, fw, fh, fw * 3 + pad, ColourFormat::Rgb888).unwrap()),
            depth: Some(DepthImage::with_stride(&d_buf, fw, fh, fw * 4 + pad, DepthFormat::F32Le).unwrap()),
        };
        let crop = if centred { Crop::Centre } else { Crop::At { top: at.0.min(fh - h), left: at.1.min(fw - w) } };
        let shape = Shape::new(channels, h, w);
        let mut f = vec![0f32; shape.len()];
        let win = match to_f32(&frame, crop, shape, &mut f) {
            Ok(win) => win,
            Err(PreprocessError::NoValidDepth) => {
                prop_assert!(channels != 3);
                return Ok(());
            }
            Err(e) => panic!("{e}"),
        };
        let want = reference_chw(&rgb, &depth, fw, win.top, win.left, h, w, channels);
        prop_assert_eq!(
            f.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let mut q = vec![0i8; shape.len()];
        prop_assert_eq!(to_int8(&frame, crop, shape, Q, &mut q), Ok(win));
        let mut qf = vec![0i8; shape.len()];
        quantize_chw(&f, shape, Q, &mut qf).unwrap();
        prop_assert_eq!(q, qf);
        // int16 (zero point 0): each value is the HWC value's quantize16.
        let q16 = QuantParams::new(1.0 / 16384.0, 0);
        let mut v16 = vec![0i16; shape.len()];
        prop_assert_eq!(to_int16(&frame, crop, shape, q16, &mut v16), Ok(win));
        for c in 0..channels {
            for p in 0..h * w {
                let want = (f[c * h * w + p] * 16384.0).round().clamp(-32768.0, 32767.0) as i16;
                prop_assert_eq!(v16[p * channels + c], want);
            }
        }
        prop_assert_eq!(
            to_int16(&frame, crop, shape, QuantParams::new(1.0 / 16384.0, 3), &mut v16),
            Err(PreprocessError::InputQuant)
        );
    }

    /// RGB565 and z16 frames are pre-processed exactly as the RGB888 and f32 frames of the
    /// values they stand for.
    #[test]
    fn rgb565_and_z16_equal_their_widened_frames(
        fw in 4usize..32, fh in 4usize..32, seed in 0u32..1000, zeros in any::<bool>(), be in any::<bool>(),
    ) {
        let px: Vec<u16> = (0..fw * fh).map(|i| ((i as u32).wrapping_mul(40503).wrapping_add(seed * 977) >> 3) as u16).collect();
        let c565: Vec<u8> = px.iter().flat_map(|v| if be { v.to_be_bytes() } else { v.to_le_bytes() }).collect();
        let c888: Vec<u8> = px.iter().flat_map(|&v| rgb565(v)).collect();
        let z: Vec<u16> = (0..fw * fh).map(|i| if zeros && i % 5 == 0 { 0 } else { 300 + ((i as u32 * 13 + seed) % 1700) as u16 }).collect();
        let scale = 0.001f32;
        let zb: Vec<u8> = z.iter().flat_map(|v| v.to_le_bytes()).collect();
        let zf: Vec<f32> = z.iter().map(|&u| if u == 0 { f32::NAN } else { u as f32 * scale }).collect();
        let zfb = le_bytes(&zf);
        let fmt = if be { ColourFormat::Rgb565Be } else { ColourFormat::Rgb565Le };
        let raw = Frame {
            colour: Some(ColourImage::new(&c565, fw, fh, fmt).unwrap()),
            depth: Some(DepthImage::new(&zb, fw, fh, DepthFormat::Z16Le { metres_per_unit: scale }).unwrap()),
        };
        let wide = Frame {
            colour: Some(ColourImage::new(&c888, fw, fh, ColourFormat::Rgb888).unwrap()),
            depth: Some(DepthImage::new(&zfb, fw, fh, DepthFormat::F32Le).unwrap()),
        };
        for channels in [1, 3, 4] {
            let shape = Shape::new(channels, fh.min(16), fw.min(16));
            let (mut a, mut b) = (vec![0i8; shape.len()], vec![0i8; shape.len()]);
            prop_assert_eq!(to_int8(&raw, Crop::Centre, shape, Q, &mut a), to_int8(&wide, Crop::Centre, shape, Q, &mut b));
            prop_assert_eq!(a, b);
        }
    }
}

#[test]
fn camera_files_round_trip_and_reject_forgeries() {
    let (w, h) = (5usize, 3usize);
    let c565: Vec<u8> = (0..w * h * 2).map(|i| i as u8).collect();
    let z: Vec<u8> = (0..(w * h) as u16)
        .flat_map(|v| (v * 3).to_le_bytes())
        .collect();
    let frame = Frame {
        colour: Some(ColourImage::new(&c565, w, h, ColourFormat::Rgb565Be).unwrap()),
        depth: Some(
            DepthImage::new(
                &z,
                w,
                h,
                DepthFormat::Z16Le {
                    metres_per_unit: 0.00025,
                },
            )
            .unwrap(),
        ),
    };
    let bytes = encode_camera_file(&frame).unwrap();
    // 32 + 30 colour bytes padded to 32 + 30 depth bytes.
    assert_eq!(bytes.len(), 32 + 32 + 30);
    assert_eq!(parse_camera_file(&bytes), Ok(frame));
    // Padded strides are written tightly packed.
    let padded: Vec<u8> = c565
        .chunks(w * 2)
        .flat_map(|r| r.iter().copied().chain([1, 2, 3]))
        .collect();
    let pf = Frame {
        colour: Some(
            ColourImage::with_stride(&padded, w, h, w * 2 + 3, ColourFormat::Rgb565Be).unwrap(),
        ),
        depth: frame.depth,
    };
    assert_eq!(encode_camera_file(&pf).unwrap(), bytes);
    // Every truncation, and every single-byte change of the header, is an error or the same
    // kind of frame with the same lengths (never a panic).
    for n in 0..bytes.len() {
        assert!(parse_camera_file(&bytes[..n]).is_err(), "truncated to {n}");
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(matches!(
        parse_camera_file(&longer),
        Err(CameraFileError::Length { .. })
    ));
    for i in 0..CAMERA_FILE_HEADER {
        for v in [0u8, 1, 2, 3, 0x7f, 0x80, 0xff] {
            let mut b = bytes.clone();
            b[i] = v;
            let _ = parse_camera_file(&b);
        }
    }
    let mut bad = bytes.clone();
    bad[0] = b'X';
    assert_eq!(parse_camera_file(&bad), Err(CameraFileError::BadMagic));
    let mut bad = bytes.clone();
    bad[4] = 2;
    assert_eq!(
        parse_camera_file(&bad),
        Err(CameraFileError::Version { found: 2 })
    );
    let mut bad = bytes.clone();
    bad[6] = 9;
    assert!(matches!(
        parse_camera_file(&bad),
        Err(CameraFileError::Format { colour: 9, .. })
    ));
    let mut bad = bytes.clone();
    bad[16..20].copy_from_slice(&0f32.to_le_bytes());
    assert_eq!(
        parse_camera_file(&bad),
        Err(CameraFileError::Image(PreprocessError::DepthScale))
    );
    let mut bad = bytes.clone();
    bad[8] = 6; // width 6: the sections no longer match
    let e = parse_camera_file(&bad).unwrap_err();
    assert!(
        matches!(
            e,
            CameraFileError::SectionSize {
                section: "colour",
                ..
            }
        ),
        "{e:?}"
    );
    // The message names the field and both values, never the same figure twice.
    let text = std::format!("{e}");
    if let CameraFileError::SectionSize {
        declared, expected, ..
    } = e
    {
        assert_ne!(declared, expected);
        assert!(text.contains("colour bytes field"), "{text}");
        assert!(text.contains(&std::format!("says {declared}")), "{text}");
        assert!(text.contains(&std::format!("give {expected}")), "{text}");
    }
    // A wrong depth section size, with the file length right, names the depth field.
    let mut bad = bytes.clone();
    let d = u32::from_le_bytes([bad[24], bad[25], bad[26], bad[27]]);
    bad[24..28].copy_from_slice(&(d + 4).to_le_bytes());
    assert!(matches!(
        parse_camera_file(&bad),
        Err(CameraFileError::SectionSize {
            section: "depth",
            ..
        })
    ));
    // Huge dimensions do not overflow.
    let mut bad = bytes.clone();
    bad[8..16].copy_from_slice(&[0xff; 8]);
    assert!(matches!(
        parse_camera_file(&bad),
        Err(CameraFileError::SectionSize { .. })
    ));
}

/// Defect 12 of issue 24: the padding after the colour rows (0 to 3 bytes, so that the depth
/// section starts at a multiple of 4) must be zero, as the format says; a 113 x 113 frame with
/// 0xFF there was accepted.
#[test]
fn camera_file_padding_must_be_zero() {
    let (w, h) = (113usize, 113usize);
    let rgb = rgb888(w, h, 3);
    let depth = le_bytes(&depth_f32(w, h, 4));
    let c565: Vec<u8> = (0..w * h * 2).map(|i| (i * 7) as u8).collect();
    let rgb_d = Frame {
        colour: Some(ColourImage::new(&rgb, w, h, ColourFormat::Rgb888).unwrap()),
        depth: Some(DepthImage::new(&depth, w, h, DepthFormat::F32Le).unwrap()),
    };
    let colour_only = Frame {
        colour: Some(ColourImage::new(&c565, w, h, ColourFormat::Rgb565Le).unwrap()),
        depth: None,
    };
    // RGB888: 38,307 colour bytes and 1 padding byte; RGB565: 25,538 and 2.
    for (frame, pad) in [(rgb_d, 1usize), (colour_only, 2)] {
        let bytes = encode_camera_file(&frame).unwrap();
        let bpp = frame.colour.unwrap().format().bytes_per_pixel();
        let pad_at = CAMERA_FILE_HEADER + w * h * bpp;
        assert_eq!((pad_at + pad) % 4, 0);
        assert!(bytes[pad_at..pad_at + pad].iter().all(|&b| b == 0));
        assert_eq!(parse_camera_file(&bytes), Ok(frame));
        for i in 0..pad {
            for value in [0xFFu8, 1, 0x80] {
                let mut bad = bytes.clone();
                bad[pad_at + i] = value;
                let e = parse_camera_file(&bad).unwrap_err();
                assert_eq!(
                    e,
                    CameraFileError::Padding {
                        offset: pad_at + i,
                        value
                    }
                );
                let text = std::format!("{e}");
                assert!(
                    text.contains("padding") && text.contains(&std::format!("{}", pad_at + i)),
                    "{text}"
                );
            }
        }
        // The byte before the padding is colour data: any value parses.
        let mut last = bytes.clone();
        last[pad_at - 1] ^= 0xFF;
        assert!(parse_camera_file(&last).is_ok());
    }
}
