//! The bad-input table: every case gets its documented 4xx (REST) or gRPC code and a
//! message naming the problem, never a 5xx or a panic, and the server answers a good
//! request right after each.

mod api_support;

use api_support::*;
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as BASE64;
use flowdepth::api::pb;
use flowdepth::io::npy::{encode_npy_flow, encode_npy_map};
use flowdepth::grid::Grid;
use serde_json::{Value, json};

/// How a case is sent.
enum Send {
    Json(Value),
    Raw { content_type: &'static str, body: Vec<u8> },
    Multipart(Vec<(String, Vec<u8>)>),
    Token(Option<&'static str>),
    Query(&'static str, Value),
    Grpc(pb::EstimateRequest),
    GrpcToken(Option<&'static str>, pb::EstimateRequest),
}

struct Case {
    name: &'static str,
    send: Send,
    /// HTTP status, or the gRPC code for gRPC cases.
    want: u16,
    grpc: Option<tonic::Code>,
    /// Substrings the message must contain (the field and the problem).
    says: &'static [&'static str],
}

fn base() -> Value {
    let f = frames(48, 36, 3, 3);
    let mut r = request_json(&f);
    r["options"]["refine"] = json!(false);
    r
}

fn base_pb() -> pb::EstimateRequest {
    let f = frames(48, 36, 3, 3);
    let mut r = request_pb(&f);
    r.options.as_mut().unwrap().refine = Some(false);
    r
}

fn with(mut r: Value, edit: impl FnOnce(&mut Value)) -> Value {
    edit(&mut r);
    r
}

fn with_pb(mut r: pb::EstimateRequest, edit: impl FnOnce(&mut pb::EstimateRequest)) -> pb::EstimateRequest {
    edit(&mut r);
    r
}

/// A 16-bit PNG (grayscale, or RGB for `rgb`) whose header declares `w` x `h` pixels but
/// whose data is one pixel's: a decoder that trusts the header allocates the declared size.
fn png16_declaring(w: u32, h: u32, rgb: bool) -> Vec<u8> {
    let mut png = Vec::new();
    let encoded = if rgb {
        image::DynamicImage::ImageRgb16(image::ImageBuffer::new(1, 1)).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
    } else {
        image::DynamicImage::ImageLuma16(image::ImageBuffer::new(1, 1)).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
    };
    encoded.unwrap();
    // The IHDR chunk: length (8..12), type (12..16), width (16..20), height (20..24), ..., CRC (29..33).
    png[16..20].copy_from_slice(&w.to_be_bytes());
    png[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

fn cases() -> Vec<Case> {
    let valid_png = b64(&base()["frames"][0]["image"]["data"]);
    let truncated = BASE64.encode(&valid_png[..valid_png.len() / 2]);
    let (w, h) = (48usize, 36usize);
    let json_case = |name, r: Value, want, says| Case { name, send: Send::Json(r), want, grpc: None, says };
    let grpc_case = |name, r: pb::EstimateRequest, code, says| Case { name, send: Send::Grpc(r), want: 0, grpc: Some(code), says };
    let bad = tonic::Code::InvalidArgument;
    vec![
        json_case("corrupt PNG", with(base(), |r| r["frames"][0]["image"]["data"] = json!(BASE64.encode(b"\x89PNG\r\n\x1a\nthis is not a png"))), 400, &["frames[0].image", "not a valid PNG or JPEG"]),
        json_case("truncated PNG", with(base(), |r| r["frames"][1]["image"]["data"] = json!(truncated)), 400, &["frames[1].image", "not a valid PNG or JPEG"]),
        json_case("empty image", with(base(), |r| r["frames"][1]["image"]["data"] = json!("")), 400, &["frames[1].image", "empty"]),
        json_case(
            "raw buffer of the wrong length",
            with(base(), |r| r["frames"][1]["image"] = json!({"data": BASE64.encode(vec![7u8; w * h * 3 - 5]), "format": "rgb8", "width": w, "height": h})),
            400,
            &["frames[1].image", "raw image: truncated: expected 5184 bytes, got 5179"],
        ),
        json_case(
            "raw image without its size",
            with(base(), |r| r["frames"][1]["image"] = json!({"data": BASE64.encode(vec![7u8; 12]), "format": "gray8"})),
            400,
            &["frames[1].image", "width and height"],
        ),
        json_case(
            "frames of different sizes without per-frame intrinsics",
            with(base(), |r| {
                r["intrinsics"] = r["frames"][0]["intrinsics"].clone();
                for f in r["frames"].as_array_mut().unwrap() {
                    f.as_object_mut().unwrap().remove("intrinsics");
                }
                r["frames"][2]["image"] = json!({"data": BASE64.encode(vec![9u8; 40 * 30 * 3]), "format": "rgb8", "width": 40, "height": 30});
            }),
            400,
            &["frames[2].image", "40x30, but frames[0] is 48x36", "share one size"],
        ),
        json_case(
            "frames of different sizes with their own intrinsics",
            with(base(), |r| {
                r["frames"][1]["image"] = json!({"data": BASE64.encode(vec![9u8; 40 * 30 * 3]), "format": "rgb8", "width": 40, "height": 30});
                r["frames"][1]["intrinsics"] = json!({"fx": 30.0, "fy": 30.0, "cx": 19.5, "cy": 14.5});
            }),
            400,
            &["frames[1].image", "40x30, but frames[0] is 48x36", "share one size"],
        ),
        json_case("missing intrinsics", with(base(), |r| { r["frames"][1].as_object_mut().unwrap().remove("intrinsics"); }), 400, &["frames[1].intrinsics", "missing"]),
        json_case("missing pose", with(base(), |r| { r["frames"][1].as_object_mut().unwrap().remove("c2w"); }), 400, &["frames[1].pose", "missing"]),
        json_case("c2w and w2c both", with(base(), |r| r["frames"][0]["w2c"] = r["frames"][0]["c2w"].clone()), 400, &["frames[0].pose", "not both"]),
        json_case("pose with 3 rows", with(base(), |r| { r["frames"][0]["c2w"].as_array_mut().unwrap().pop(); }), 400, &["frames[0].pose", "4 rows of 4 numbers"]),
        json_case("non-orthonormal rotation", with(base(), |r| r["frames"][1]["c2w"][0][1] = json!(0.5)), 400, &["frames[1].pose", "rotation is not orthonormal"]),
        json_case("reflection instead of rotation", with(base(), |r| {
            r["frames"][1]["c2w"] = json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]);
        }), 400, &["frames[1].pose", "determinant"]),
        // The baseline overflowed to infinity: the depth came back NaN, with confidence 1 under fusion none.
        json_case("camera far beyond any world", with(base(), |r| r["frames"][2]["c2w"][0][3] = json!(1e308)), 400, &["frames[2].pose", "the camera is 1.000e308 m from the world origin along an axis"]),
        json_case("pose last row", with(base(), |r| r["frames"][2]["c2w"][3][0] = json!(1.0)), 400, &["frames[2].pose[3]", "last row"]),
        json_case("zero focal length", with(base(), |r| r["frames"][0]["intrinsics"]["fx"] = json!(0.0)), 400, &["frames[0].intrinsics.fx", "focal length must be positive"]),
        json_case("negative focal length", with(base(), |r| r["frames"][2]["intrinsics"]["fy"] = json!(-100.0)), 400, &["frames[2].intrinsics.fy", "focal length must be positive"]),
        json_case("principal point outside the image", with(base(), |r| r["frames"][1]["intrinsics"]["cx"] = json!(480.0)), 400, &["frames[1].intrinsics", "principal point", "outside the 48x36 image"]),
        json_case("normalised intrinsics", with(base(), |r| {
            let k = &mut r["frames"][1]["intrinsics"];
            for (key, size) in [("fx", 48.0), ("cx", 48.0), ("fy", 36.0), ("cy", 36.0)] {
                k[key] = json!(k[key].as_f64().unwrap() / size);
            }
        }), 400, &["frames[1].intrinsics.fx", "degree angle of view across the image width of 48 px, outside 1-170 degrees", "in pixels of this image"]),
        json_case("infinite number in JSON", Value::Null, 400, &["number out of range"]),
        json_case("target index out of range", with(base(), |r| r["targets"] = json!([9])), 400, &["targets[0]", "frame 9 is out of range"]),
        json_case("duplicated target", with(base(), |r| r["targets"] = json!([2, 2])), 400, &["targets[1]", "listed twice"]),
        json_case("target name unknown", with(base(), |r| r["targets"] = json!(["nope"])), 400, &["targets[0]", "no frame is named 'nope'"]),
        json_case("empty window", json!({"frames": []}), 400, &["frames", "no frames"]),
        json_case("too many frames", {
            let f = frames(48, 36, 7, 4);
            request_json(&f)
        }, 413, &["frames", "more than 6 frames in the request"]),
        // 1.3 MB of JSON; parsed, each empty frame would be some hundred bytes. The first
        // frame's null pose must not stop the count.
        json_case("100000 empty frames", json!({"frames": std::iter::once(json!({"image": {}, "c2w": null})).chain(std::iter::repeat_n(json!({"image": {}}), 100_000)).collect::<Vec<_>>()}), 413, &[
            "frames",
            "more than 6 frames in the request (a window holds at most 6 frames, --max-frames; counted before it is decoded)",
        ]),
        // serde reads a struct from an array of its fields too: the count follows it there.
        json_case("100000 empty frames, the request as an array", json!([vec![json!({"image": {}}); 100_000]]), 413, &["frames", "more than 6 frames in the request"]),
        // The parser would buffer the whole value before refusing it.
        json_case("a target of 100000 numbers", with(base(), |r| r["targets"] = json!([vec![0; 100_000]])), 400, &["targets[0]", "expected a frame index or a frame name"]),
        json_case("100000 targets", with(base(), |r| r["targets"] = json!(vec![0; 100_000])), 413, &["targets", "more than 4 targets in the request (--max-targets"]),
        json_case("50000 empty proposals", with(base(), |r| r["proposals"] = json!(vec![json!({"target": 1, "depth": {}}); 50_000])), 413, &["proposals", "more than 24 proposals in the request"]),
        json_case("40000 empty flows", with(base(), |r| r["flows"] = json!(vec![json!({"target": 1, "source": 0, "flow": {}}); 40_000])), 413, &["flows", "more than 30 flows in the request"]),
        json_case("pose with 100000 rows", with(base(), |r| r["frames"][1]["c2w"] = json!(vec![json!([]); 100_000])), 400, &["frames[1].pose", "4 rows of 4 numbers"]),
        json_case("pose row of 5 numbers", with(base(), |r| r["frames"][2]["c2w"][1] = json!([0, 1, 0, 0, 0])), 400, &["frames[2].pose", "4 rows of 4 numbers"]),
        json_case("too many pixels", {
            let f = frames(160, 120, 3, 5);
            request_json(&f)
        }, 413, &["frames[0].image", "160x120 = 19200 pixels exceeds the limit of 12288"]),
        json_case("too many targets", {
            let f = frames(48, 36, 6, 6);
            with(request_json(&f), |r| r["targets"] = json!([0, 1, 2, 3, 4]))
        }, 413, &["targets", "more than 4 targets in the request"]),
        json_case("no source for any target", with(base(), |r| {
            let first = r["frames"][0]["c2w"].clone();
            for f in r["frames"].as_array_mut().unwrap() {
                f["c2w"] = first.clone();
            }
        }), 400, &["frames", "no frame has a source"]),
        json_case("target without a source", with(base(), |r| {
            r["options"]["min_baseline_m"] = json!(100.0);
            r["targets"] = json!([1]);
        }), 400, &["targets[0]", "has no source"]),
        json_case("proposal of the wrong size", with(base(), |r| {
            r["targets"] = json!([2]);
            r["proposals"] = json!([{"target": 2, "depth": {"data": f32_b64(&[1.0; 100]), "width": 10, "height": 10}}]);
        }), 400, &["frames[2].proposals[0].depth", "is 10x10 but frame '002' is 48x36"]),
        json_case("negative depth in a proposal", with(base(), |r| {
            r["targets"] = json!([2]);
            let mut d = vec![2.0f32; w * h];
            d[w + 3] = -1.0;
            r["proposals"] = json!([{"target": 2, "depth": {"data": f32_b64(&d), "width": w, "height": h}}]);
        }), 400, &["frames[2].proposals[0].depth", "-1 at row 1, column 3 is not a depth in 0-1e6 m (0 = no depth)"]),
        // Scaled by the poses' fit (scale_from poses), 3.4e38 m overflowed the fused depth to infinity.
        json_case("depth beyond any scene in a proposal", with(base(), |r| {
            r["targets"] = json!([2]);
            r["options"]["scale_from"] = json!("poses");
            let mut d = vec![2.0f32; w * h];
            d[2 * w] = 3.4e38;
            r["proposals"] = json!([{"target": 2, "depth": {"data": f32_b64(&d), "width": w, "height": h}}]);
        }), 400, &["frames[2].proposals[0].depth", "at row 2, column 0 is not a depth in 0-1e6 m (0 = no depth)"]),
        json_case("confidence above 1", with(base(), |r| {
            r["targets"] = json!([0]);
            r["proposals"] = json!([{"target": 0, "depth": {"data": f32_b64(&vec![2.0; w * h]), "width": w, "height": h},
                "confidence": {"data": BASE64.encode(encode_npy_map(&Grid::filled(w, h, 1.5f32))), "encoding": "npy"}}]);
        }), 400, &["frames[0].proposals[0].confidence", "1.5", "not a confidence in [0, 1]"]),
        json_case("proposal for a frame out of range", with(base(), |r| {
            r["proposals"] = json!([{"target": 5, "depth": {"data": f32_b64(&vec![2.0; w * h]), "width": w, "height": h}}]);
        }), 400, &["proposals[0].target", "frame 5 is out of range"]),
        json_case("float32 map of the wrong length", with(base(), |r| {
            r["proposals"] = json!([{"target": 1, "depth": {"data": f32_b64(&[2.0; 7]), "width": w, "height": h}}]);
        }), 400, &["proposals[0].depth", "needs 6912 bytes, got 28"]),
        json_case("PNG16 proposal without scale", with(base(), |r| {
            r["proposals"] = json!([{"target": 1, "depth": {"data": BASE64.encode(b"x"), "encoding": "png16"}}]);
        }), 400, &["proposals[0].depth.scale", "needs its scale"]),
        // Refused from the header: decoded, these PNGs of a few hundred bytes would hold 20 and 60 GB.
        json_case("PNG16 proposal declaring 100000x100000 pixels", with(base(), |r| {
            r["proposals"] = json!([{"target": 1, "depth": {"data": BASE64.encode(png16_declaring(100_000, 100_000, false)), "encoding": "png16", "scale": 256.0}}]);
        }), 400, &["proposals[0].depth", "map is 100000x100000 but frame '001' is 48x36"]),
        json_case("KITTI flow PNG declaring 100000x100000 pixels", with(base(), |r| {
            r["flows"] = json!([{"target": 2, "source": 0, "flow": {"data": BASE64.encode(png16_declaring(100_000, 100_000, true)), "encoding": "kitti_png"}}]);
        }), 400, &["flows[0].flow", "flow is 100000x100000 but frame '002' is 48x36"]),
        json_case("flow of the wrong size", with(base(), |r| {
            r["flows"] = json!([{"target": 2, "source": 0, "flow": {"data": BASE64.encode(encode_npy_flow(&Grid::filled(10, 10, [0.0f32; 2]))), "encoding": "npy"}}]);
        }), 400, &["flows[0].flow", "flow is 10x10 but frame '002' is 48x36"]),
        json_case("proposal for a frame that is not a target", with(base(), |r| {
            r["targets"] = json!([2]);
            r["proposals"] = json!([{"target": 0, "depth": {"data": f32_b64(&vec![2.0; w * h]), "width": w, "height": h}}]);
        }), 400, &["frames[0].proposals", "frame '000' is not a target of this request (the targets: '002')"]),
        json_case("flow from a frame that is not a target", with(base(), |r| {
            r["targets"] = json!([2]);
            r["flows"] = json!([{"target": 0, "source": 1, "flow": {"data": f32_b64(&vec![0.0; w * h * 2]), "width": w, "height": h}}]);
        }), 400, &["flows", "the flow '000' -> '001' would not be used: '000' is not a target of this request"]),
        json_case("flow to a frame that is not a source", with(base(), |r| {
            r["targets"] = json!([2]);
            r["flows"] = json!([{"target": 2, "source": 1, "flow": {"data": f32_b64(&vec![0.0; w * h * 2]), "width": w, "height": h}}]);
        }), 400, &["flows", "the flow '002' -> '001' would not be used: the sources of target '002' are '000'"]),
        json_case("flow with NaN", with(base(), |r| {
            r["targets"] = json!([2]);
            let mut flow = vec![0.0f32; w * h * 2];
            flow[0] = f32::NAN;
            r["flows"] = json!([{"target": 2, "source": 0, "flow": {"data": f32_b64(&flow), "width": w, "height": h}}]);
        }), 400, &["flow[002 -> 000]", "not finite"]),
        json_case("flow from a frame to itself", with(base(), |r| {
            r["flows"] = json!([{"target": 1, "source": 1, "flow": {"data": f32_b64(&[0.0; 2]), "width": 1, "height": 1}}]);
        }), 400, &["flows[0]", "target and source are both frame 1"]),
        json_case("unknown enum value", with(base(), |r| r["options"]["fusion"] = json!("magic")), 400, &["options.fusion", "unknown variant `magic`"]),
        json_case("unknown scale source", with(base(), |r| r["options"]["scale_from"] = json!("gps")), 400, &["options.scale_from", "unknown variant `gps`"]),
        json_case("too many scale sources", with(base(), |r| r["options"]["scale_sources"] = json!(65)), 400, &["options.scale_sources", "must be at most 64 frames, got 65"]),
        json_case("unknown map encoding", with(base(), |r| {
            r["proposals"] = json!([{"target": 1, "depth": {"data": "", "encoding": "tiff"}}]);
        }), 400, &["proposals[0].depth.encoding", "unknown variant `tiff`"]),
        json_case("unknown field", with(base(), |r| r["frames"][0]["colour"] = json!(1)), 400, &["frames[0]", "unknown field `colour`"]),
        json_case("negative sigma", with(base(), |r| r["options"]["sigma"] = json!(-1.0)), 400, &["options.sigma", "must be a finite number > 0"]),
        json_case("three sources per side", with(base(), |r| r["options"]["sources_per_side"] = json!(3)), 400, &["options.sources_per_side", "must be 1 or 2, got 3"]),
        json_case("negative rotation prior", with(base(), |r| r["options"]["refine_options"] = json!({"rotation_prior_deg": -1.0})), 400, &[
            "options.refine_options.rotation_prior_deg",
            "must be between 0.001 and 180 degrees, got -1",
        ]),
        // Before its range was checked, this prior hung the worker in the line search.
        json_case("rotation prior too narrow for f64", with(base(), |r| r["options"]["refine_options"] = json!({"rotation_prior_deg": 1e-300})), 400, &[
            "options.refine_options.rotation_prior_deg",
            "must be between 0.001 and 180 degrees",
        ]),
        json_case("refinement iterations past the cap", with(base(), |r| r["options"]["refine_options"] = json!({"max_iterations": 1_000_000_000u64})), 400, &[
            "options.refine_options",
            "max_iterations at most 10000",
        ]),
        json_case("onnx fusion without a model", with(base(), |r| r["options"]["fusion"] = json!("onnx")), 400, &["options.fusion", "no fusion model is loaded"]),
        json_case("onnx flow without a model", with(base(), |r| r["flow"] = json!({"backend": "onnx"})), 400, &["options.flow_backend", "no flow model is loaded"]),
        json_case("onnx flow with a preset", with(base(), |r| r["flow"] = json!({"backend": "onnx", "preset": "fast"})), 400, &["options.flow_preset", "presets are for the builtin"]),
        json_case("duplicate frame names", with(base(), |r| r["frames"][1]["name"] = json!("000")), 400, &["frames[1].name", "'000' is also the name of frames[0]"]),
        json_case("bad base64", with(base(), |r| r["frames"][0]["image"]["data"] = json!("@@@not base64@@@")), 400, &["frames[0].image.data", "bad base64"]),
        json_case("data and part both", with(base(), |r| r["frames"][0]["image"]["part"] = json!("x")), 400, &["frames[0].image", "not both"]),
        Case {
            name: "invalid JSON",
            send: Send::Raw { content_type: "application/json", body: b"{\"frames\": [".to_vec() },
            want: 400,
            grpc: None,
            says: &["body", "invalid JSON"],
        },
        Case {
            name: "characters after the JSON document",
            send: Send::Raw { content_type: "application/json", body: format!("{} {{}}", base()).into_bytes() },
            want: 400,
            grpc: None,
            says: &["body", "invalid JSON: trailing characters"],
        },
        json_case(
            "PNG16 depth scale below 1",
            with(base(), |r| r["output"] = json!({"encoding": "png16", "depth_scale": 1e-30})),
            400,
            &["output.depth_scale", "must be a finite number >= 1"],
        ),
        Case {
            name: "wrong content type",
            send: Send::Raw { content_type: "text/plain", body: b"hello".to_vec() },
            want: 415,
            grpc: None,
            says: &["expected application/json or multipart/form-data, got text/plain"],
        },
        Case {
            name: "oversized body",
            send: Send::Raw { content_type: "application/json", body: vec![b' '; (2 << 20) + 10] },
            want: 413,
            grpc: None,
            says: &["body", "exceeds the limit of 2097152 bytes"],
        },
        Case {
            name: "missing multipart part",
            send: Send::Multipart(vec![("request".into(), with(base(), |r| r["frames"][0]["image"] = json!({"part": "img0"})).to_string().into_bytes())]),
            want: 400,
            grpc: None,
            says: &["frames[0].image.part", "no multipart part named 'img0'"],
        },
        Case {
            name: "multipart without the request part",
            send: Send::Multipart(vec![("img0".into(), valid_png.clone())]),
            want: 400,
            grpc: None,
            says: &["request", "missing multipart part 'request'"],
        },
        Case {
            name: "multipart part the request does not refer to",
            send: Send::Multipart(vec![("request".into(), base().to_string().into_bytes()), ("img9".into(), valid_png.clone())]),
            want: 400,
            grpc: None,
            says: &["body", "the multipart part 'img9' is not referred to by the request"],
        },
        // A million empty parts took a 60 MB body to 212 MiB and 2 s of parsing.
        Case {
            name: "more multipart parts than any request refers to",
            send: Send::Multipart(std::iter::once(("request".into(), base().to_string().into_bytes())).chain((0..85).map(|i| (format!("p{i}"), vec![]))).collect()),
            want: 413,
            grpc: None,
            says: &["body", "more than 85 multipart parts in the request (the request and one for each image, proposal depth and confidence, and flow of a window of at most 6 frames"],
        },
        Case {
            name: "two multipart request parts",
            send: Send::Multipart(vec![("request".into(), base().to_string().into_bytes()), ("request".into(), with(base(), |r| r["targets"] = json!([0])).to_string().into_bytes())]),
            want: 400,
            grpc: None,
            says: &["body", "two multipart parts are named 'request'"],
        },
        Case { name: "bad token", send: Send::Token(Some("wrong")), want: 401, grpc: None, says: &["wrong bearer token"] },
        Case { name: "missing token", send: Send::Token(None), want: 401, grpc: None, says: &["missing bearer token"] },
        Case { name: "format without target", send: Send::Query("?format=npy", base()), want: 400, grpc: None, says: &["query", "target and format go together"] },
        Case { name: "map without a file format", send: Send::Query("?map=confidence", base()), want: 400, grpc: None, says: &["query", "map picks the file of ?target&format=png16|npy|float32"] },
        Case { name: "colourised confidence", send: Send::Query("?target=1&format=viz&map=confidence", base()), want: 400, grpc: None, says: &["query", "viz is always the colourised depth"] },
        Case { name: "unknown file format", send: Send::Query("?target=1&format=tiff", base()), want: 400, grpc: None, says: &["query", "format"] },
        Case { name: "file of a frame that is not a target", send: Send::Query("?target=2&format=npy", with(base(), |r| r["targets"] = json!([0]))), want: 400, grpc: None, says: &["target", "frame 2 is not among the request's targets"] },
        // gRPC: the same validation, and what only protobuf can carry.
        grpc_case("gRPC: NaN in a pose", with_pb(base_pb(), |r| r.frames[0].pose.as_mut().unwrap().matrix[3] = f64::NAN), bad, &["frames[0].pose[0][3]", "NaN is not a finite number"]),
        grpc_case("gRPC: world-to-camera pose of a camera far beyond any world", with_pb(base_pb(), |r| {
            let pose = r.frames[1].pose.as_mut().unwrap();
            (pose.matrix[7], pose.convention) = (-2e10, pb::PoseConvention::WorldToCamera as i32);
        }), bad, &["frames[1].pose", "the camera is 2.000e10 m from the world origin along an axis"]),
        grpc_case("gRPC: infinite focal length", with_pb(base_pb(), |r| r.frames[1].intrinsics.as_mut().unwrap().fx = f64::INFINITY), bad, &["frames[1].intrinsics.fx", "inf is not a finite number"]),
        grpc_case("gRPC: NaN sigma", with_pb(base_pb(), |r| r.options.as_mut().unwrap().sigma = Some(f64::NAN)), bad, &["options.sigma", "NaN"]),
        grpc_case("gRPC: no sources per side", with_pb(base_pb(), |r| r.options.as_mut().unwrap().sources_per_side = Some(0)), bad, &["options.sources_per_side", "must be 1 or 2, got 0"]),
        grpc_case(
            "gRPC: NaN rotation prior",
            with_pb(base_pb(), |r| r.options.as_mut().unwrap().refine_options = Some(pb::RefineOptions { rotation_prior_deg: Some(f64::NAN), ..Default::default() })),
            bad,
            &["options.refine_options.rotation_prior_deg", "NaN"],
        ),
        grpc_case("gRPC: NaN PNG16 depth scale", with_pb(base_pb(), |r| r.options.as_mut().unwrap().depth_scale = f32::NAN), bad, &["options.depth_scale", "got NaN"]),
        grpc_case("gRPC: NaN baseline threshold", with_pb(base_pb(), |r| r.options.as_mut().unwrap().min_baseline_m = Some(f64::NAN)), bad, &["options.min_baseline_m", "NaN"]),
        grpc_case("gRPC: pose of 15 numbers", with_pb(base_pb(), |r| { r.frames[2].pose.as_mut().unwrap().matrix.pop(); }), bad, &["frames[2].pose", "expected 16 numbers", "got 15"]),
        grpc_case("gRPC: missing pose", with_pb(base_pb(), |r| r.frames[0].pose = None), bad, &["frames[0].pose", "missing"]),
        grpc_case("gRPC: missing image", with_pb(base_pb(), |r| r.frames[1].image = None), bad, &["frames[1].image", "missing"]),
        grpc_case("gRPC: unknown enum value", with_pb(base_pb(), |r| r.options.as_mut().unwrap().fusion = 42), bad, &["options.fusion", "unknown enum value 42"]),
        grpc_case("gRPC: unknown scale source", with_pb(base_pb(), |r| r.options.as_mut().unwrap().scale_from = 4), bad, &["options.scale_from", "unknown enum value 4"]),
        grpc_case("gRPC: too many scale sources", with_pb(base_pb(), |r| r.options.as_mut().unwrap().scale_sources = Some(65)), bad, &["options.scale_sources", "must be at most 64 frames, got 65"]),
        grpc_case("gRPC: unknown pose convention", with_pb(base_pb(), |r| r.frames[0].pose.as_mut().unwrap().convention = 7), bad, &["frames[0].pose.convention", "unknown enum value 7"]),
        grpc_case("gRPC: raw image without pixel format", with_pb(base_pb(), |r| {
            r.frames[0].image = Some(pb::Image { kind: Some(pb::image::Kind::Raw(pb::RawImage { data: vec![0u8; 48 * 36].into(), width: 48, height: 36, format: 0 })) });
        }), bad, &["frames[0].image.raw.format", "missing"]),
        grpc_case("gRPC: target out of range", with_pb(base_pb(), |r| r.targets = vec![3]), bad, &["targets[0]", "frame 3 is out of range"]),
        grpc_case("gRPC: empty window", pb::EstimateRequest::default(), bad, &["frames", "no frames"]),
        grpc_case("gRPC: too many frames", {
            let f = frames(48, 36, 7, 8);
            request_pb(&f)
        }, tonic::Code::OutOfRange, &["frames", "more than 6 frames in the request"]),
        // 200 KB on the wire; decoded, each empty frame would be some hundred bytes.
        grpc_case("gRPC: 100000 empty frames", pb::EstimateRequest { frames: vec![pb::Frame::default(); 100_000], ..base_pb() }, tonic::Code::OutOfRange, &[
            "frames",
            "more than 6 frames in the request (a window holds at most 6 frames, --max-frames; counted before it is decoded)",
        ]),
        // Packed: 100 KB on the wire, 400 KB decoded.
        grpc_case("gRPC: 100000 targets", pb::EstimateRequest { targets: vec![0; 100_000], ..base_pb() }, tonic::Code::OutOfRange, &["targets", "more than 4 targets in the request (--max-targets"]),
        grpc_case("gRPC: 100 empty flows", pb::EstimateRequest { flows: vec![pb::SuppliedFlow::default(); 100], ..base_pb() }, tonic::Code::OutOfRange, &["flows", "more than 30 flows in the request"]),
        grpc_case("gRPC: message over the decode limit", with_pb(base_pb(), |r| {
            r.frames[0].image = Some(pb::Image { kind: Some(pb::image::Kind::Encoded(vec![0u8; (2 << 20) + 1].into())) });
        }), tonic::Code::OutOfRange, &["message length too large"]),
        Case { name: "gRPC: bad token", send: Send::GrpcToken(Some("wrong"), base_pb()), want: 0, grpc: Some(tonic::Code::Unauthenticated), says: &["wrong bearer token"] },
        Case { name: "gRPC: missing token", send: Send::GrpcToken(None, base_pb()), want: 0, grpc: Some(tonic::Code::Unauthenticated), says: &["missing bearer token"] },
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_its_code_and_a_message_naming_the_problem() {
    let server = start_with(None, test_limits(), Some(TOKEN), true).await;
    let mut grpc = server.grpc().await;
    let cases = cases();
    assert!(cases.len() >= 30, "{} cases", cases.len());
    let mut names: Vec<&str> = cases.iter().map(|c| c.name).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), cases.len(), "case names are distinct");
    let mut table = Vec::new();
    for case in cases {
        let (code, message) = match case.send {
            Send::Json(body) => {
                let r = if body.is_null() {
                    // JSON cannot say NaN; 1e999 overflows f64.
                    let text = base().to_string().replacen("\"fx\":", "\"fx\":1e999,\"_\":", 1);
                    server.post("/v1/estimate").header("content-type", "application/json").body(text).send().await.unwrap()
                } else {
                    server.post_json(&body).await
                };
                rest_error(r).await
            }
            Send::Raw { content_type, body } => rest_error(server.post("/v1/estimate").header("content-type", content_type).body(body).send().await.unwrap()).await,
            Send::Multipart(parts) => {
                let mut form = reqwest::multipart::Form::new();
                for (name, bytes) in parts {
                    form = form.part(name, reqwest::multipart::Part::bytes(bytes));
                }
                rest_error(server.post("/v1/estimate").multipart(form).send().await.unwrap()).await
            }
            Send::Token(token) => {
                let r = server.http.post(format!("{}/v1/estimate", server.rest)).json(&base());
                let r = match token {
                    Some(t) => r.bearer_auth(t),
                    None => r,
                };
                let r = r.send().await.unwrap();
                assert_eq!(r.headers()["www-authenticate"], "Bearer");
                rest_error(r).await
            }
            Send::Query(query, body) => rest_error(server.post(&format!("/v1/estimate{query}")).json(&body).send().await.unwrap()).await,
            Send::Grpc(request) => {
                let status = grpc.estimate(server.request(request)).await.expect_err(case.name);
                (status.code() as u16, status.message().to_string())
            }
            Send::GrpcToken(token, request) => {
                let mut r = tonic::Request::new(request);
                if let Some(t) = token {
                    r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
                }
                let status = grpc.estimate(r).await.expect_err(case.name);
                (status.code() as u16, status.message().to_string())
            }
        };
        let want = case.grpc.map_or(case.want, |c| c as u16);
        assert_eq!(code, want, "{}: got {code} {message}", case.name);
        for s in case.says {
            assert!(message.contains(s), "{}: message {message:?} should say {s:?}", case.name);
        }
        // The server is fine: a good request right after.
        let good = server.post_json(&base()).await;
        assert_eq!(good.status(), 200, "good request after {}", case.name);
        table.push(format!("| {} | {} | {} |", case.name, case.grpc.map_or(format!("HTTP {want}"), |c| format!("{c:?}")), message.replace('|', "/")));
    }
    let good = grpc.estimate(server.request(base_pb())).await;
    assert!(good.is_ok(), "{good:?}");
    // Metrics saw no 5xx.
    let metrics = server.http.get(format!("{}/metrics", server.rest)).send().await.unwrap().text().await.unwrap();
    // (/readyz answers 503 while warming up, by design.)
    assert!(!metrics.lines().any(|l| l.starts_with("flowdepth_requests_total") && l.contains("status=\"5") && !l.contains("/readyz")), "{metrics}");
    assert!(!metrics.contains("status=\"internal\""), "{metrics}");
    println!("| case | code | message |\n|---|---|---|\n{}", table.join("\n"));
    server.stop().await;
}

/// The status and the JSON error message of a REST error response (which must be a 4xx
/// with the documented body).
async fn rest_error(r: reqwest::Response) -> (u16, String) {
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let body: Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("JSON error body, got {status} {text}"));
    let message = body["error"]["message"].as_str().unwrap_or_else(|| panic!("error.message in {text}")).to_string();
    assert!(body["error"]["code"].is_string(), "{text}");
    (status, message)
}
