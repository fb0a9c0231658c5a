//! Weights packed offline for a target ([`eca_grasp::blob::pack`], format version 2): the
//! same bytes out of every backend that reads the layout, a typed error from those that do
//! not, `unpack` as the inverse, version-1 blobs read unchanged, and the layout tag's rules.

use crate::blob_common::{frame, random_blob, rec, small_specs};
use eca_grasp::arena::align_arena;
use eca_grasp::blob::{
    header, pack, packed_layers, record, reseal, unpack, BlobError, LayerParams, Model, Packing,
    FORMAT_VERSION, INT8_FORMAT_VERSION,
};
use eca_grasp::graph::{Arch, NetSpec, Op};
use eca_grasp::grasp::DecodeConfig;
use eca_grasp::kernels::optimized::{Int8Rows, SmladTiles, StackTiles};
use eca_grasp::kernels::{Backend, KernelError, Optimized, Reference, WeightLayout};
use eca_grasp::plan::plan;
use eca_grasp::prepare::Prepared;
use eca_grasp::runner::{RunError, Runner};
use eca_grasp::stream::{stream_plan, StreamRunner};

/// The maps CRC of `blob` on `input` with backend `B`, on the tensor schedule and on the
/// streamed one (where the graph has a streamed plan).
fn crcs<B: Backend>(blob: &[u8], input: &[i8]) -> Vec<u32> {
    let model = Model::from_bytes(blob).unwrap();
    let g = model.graph();
    let prepared = Prepared::for_backend::<B>(model).unwrap();
    let mut buf = vec![0u8; plan(g).bytes() + 16];
    let mut r = Runner::from_prepared(prepared.clone(), align_arena(&mut buf)).unwrap();
    r.input_mut().copy_from_slice(input);
    r.run_with::<B>(|_, _| {}).unwrap();
    let mut out = vec![r.maps_crc32()];
    if let Ok(sp) = stream_plan(g) {
        let mut sbuf = vec![0u8; sp.bytes() + 16];
        let mut s = StreamRunner::from_prepared(prepared, &sp, align_arena(&mut sbuf)).unwrap();
        let d = s
            .run_detect_with::<B, 4>(input, &DecodeConfig::DEFAULT)
            .unwrap();
        out.push(d.maps_crc32);
    }
    out
}

/// Packing for the Cortex-M55 stores every undilated convolution and stride-1 transposed one
/// as columns (GG-CNN2's dilated ones and the stride-2 transposed ones stay OHWI), the reference and the host's optimized backend
/// give the portable blob's bytes on both schedules, and `unpack` gives the portable blob back
/// byte for byte.
#[test]
fn packed_blobs_compute_the_portable_bytes() {
    for spec in small_specs() {
        let blob = random_blob(spec, 21);
        let (packed, n) = pack(&blob, Packing::M55).unwrap();
        let model = Model::from_bytes(&packed).unwrap();
        assert_eq!(packed_layers(&model), n);
        let mut dense = 0;
        for layer in model.layers() {
            if let LayerParams::Conv(c) = layer.params() {
                let want = if WeightLayout::Columns.allowed_for(&c.spec) {
                    dense += 1;
                    WeightLayout::Columns
                } else {
                    WeightLayout::Ohwi
                };
                assert_eq!(c.layout, want, "{spec:?} node {}", layer.index());
            }
        }
        assert!(n > 0 && n == dense, "{spec:?}: {n} packed of {dense}");
        assert_ne!(packed, blob, "{spec:?}: packing changed nothing");
        assert_eq!(unpack(&packed).unwrap(), blob, "{spec:?}");
        let input = frame(&model, 0, 9);
        let want = crcs::<Reference>(&blob, &input);
        assert_eq!(crcs::<Reference>(&packed, &input), want, "{spec:?}");
        assert_eq!(crcs::<Optimized>(&packed, &input), want, "{spec:?}");
        assert_eq!(crcs::<Optimized>(&blob, &input), want, "{spec:?}");
        // A packed model prepared by the reference, run by the backends that do not read the
        // layout (with `std` they compute those layers with the reference rows).
        let prepared = Prepared::for_backend::<Reference>(model).unwrap();
        let mut buf = vec![0u8; plan(model.graph()).bytes() + 16];
        let mut r = Runner::from_prepared(prepared, align_arena(&mut buf)).unwrap();
        r.input_mut().copy_from_slice(&input);
        r.run_with::<SmladTiles>(|_, _| {}).unwrap();
        assert_eq!(r.maps_crc32(), want[0], "{spec:?}");
        r.run_with::<Int8Rows>(|_, _| {}).unwrap();
        assert_eq!(r.maps_crc32(), want[0], "{spec:?}");
    }
}

/// The paper's network (C = 32 at 224) packs every layer columns allow, its 9 x 9 stride-1
/// transposed layer included: a row of it reads more than the Helium strip holds (66,816
/// bytes), so it runs in column strips, which the Helium rows do only with columns.
#[test]
fn the_paper_network_packs_every_layer_columns_allow() {
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224);
    let blob = random_blob(spec, 5);
    let (packed, n) = pack(&blob, Packing::M55).unwrap();
    let model = Model::from_bytes(&packed).unwrap();
    let allowed = model
        .layers()
        .filter(|l| matches!(l.params(), LayerParams::Conv(c) if WeightLayout::Columns.allowed_for(&c.spec)))
        .count();
    assert_eq!((n, allowed), (16, 16));
}

/// The board configurations that do not read columns refuse a packed blob when they prepare
/// it, with a typed error naming the layer, the layout and the backend; the portable blob
/// prepares on all of them.
#[test]
fn other_boards_refuse_a_packed_blob_with_a_typed_error() {
    let spec = NetSpec::new(Arch::EcaGraspNet, 4, 4, 16, 16);
    let blob = random_blob(spec, 4);
    let (packed, _) = pack(&blob, Packing::M55).unwrap();
    let model = Model::from_bytes(&packed).unwrap();
    let first = model
        .layers()
        .find(|l| l.layout() == WeightLayout::Columns)
        .unwrap()
        .index();
    fn refused<B: Backend>(model: Model<'_>, node: usize) {
        let e = Prepared::for_backend::<B>(model).unwrap_err();
        assert_eq!(
            e,
            RunError::Kernel {
                node,
                error: KernelError::WeightLayout {
                    layout: WeightLayout::Columns,
                    backend: B::NAME,
                },
            },
            "{}",
            B::NAME
        );
        assert!(e.to_string().contains("columns"), "{e}");
    }
    refused::<SmladTiles>(model, first);
    refused::<StackTiles>(model, first);
    refused::<Int8Rows>(model, first);
    let portable = Model::from_bytes(&blob).unwrap();
    assert!(Prepared::for_backend::<SmladTiles>(portable).is_ok());
    assert!(Prepared::for_backend::<Reference>(model).is_ok());
}

/// A version-1 blob (this writer's blob with version 1 in its header) is read and gives the
/// same maps; in version 1 the layout bits are reserved, and the blob the writer writes is
/// version 2.
#[test]
fn version_1_blobs_are_read_unchanged() {
    for spec in small_specs() {
        let blob = random_blob(spec, 33);
        assert_eq!(
            u16::from_le_bytes([blob[header::VERSION], blob[header::VERSION + 1]]),
            INT8_FORMAT_VERSION
        );
        assert_eq!((INT8_FORMAT_VERSION, FORMAT_VERSION), (2, 4));
        let mut v1 = blob.clone();
        v1[header::VERSION..header::VERSION + 2].copy_from_slice(&1u16.to_le_bytes());
        reseal(&mut v1);
        let model = Model::from_bytes(&v1).unwrap();
        assert_eq!(packed_layers(&model), 0);
        let input = frame(&model, 0, 2);
        assert_eq!(
            crcs::<Optimized>(&v1, &input),
            crcs::<Reference>(&blob, &input)
        );
        // Packing a version-1 blob writes version 2.
        let (p, _) = pack(&v1, Packing::M55).unwrap();
        assert_eq!(
            u16::from_le_bytes([p[header::VERSION], p[header::VERSION + 1]]),
            2
        );
        // A layout bit in a version-1 record is a reserved bit.
        let g = *model.graph();
        let conv = (0..g.len())
            .find(|&i| matches!(g.node(i).op, Op::Conv { .. }))
            .unwrap();
        let mut bad = v1.clone();
        bad[rec(&g, conv) + record::FLAGS] |= 1 << record::LAYOUT_SHIFT;
        reseal(&mut bad);
        assert_eq!(
            Model::from_bytes(&bad).unwrap_err(),
            BlobError::ReservedNonZero {
                offset: rec(&g, conv) + record::FLAGS
            }
        );
        for version in [0u16, FORMAT_VERSION + 1] {
            let mut b = blob.clone();
            b[header::VERSION..header::VERSION + 2].copy_from_slice(&version.to_le_bytes());
            reseal(&mut b);
            assert!(matches!(
                Model::from_bytes(&b).unwrap_err(),
                BlobError::UnsupportedVersion { found, expected: FORMAT_VERSION } if found == version
            ));
        }
    }
}

/// The layout tag's rules, checked at parse time: an unknown code, columns on a stride-2
/// transposed or a dilated convolution, and any layout bits on an op without convolution weights are
/// [`BlobError::BadWeightLayout`].
#[test]
fn layout_tags_that_contradict_their_op_are_refused() {
    for spec in small_specs() {
        let blob = random_blob(spec, 5);
        let model = Model::from_bytes(&blob).unwrap();
        let g = *model.graph();
        for i in 0..g.len() {
            let at = rec(&g, i) + record::FLAGS;
            for code in 1..=3u8 {
                let mut b = blob.clone();
                b[at] = (b[at] & !record::LAYOUT_MASK) | (code << record::LAYOUT_SHIFT);
                reseal(&mut b);
                let allowed = code == 1
                    && matches!(g.node(i).op, Op::Conv { spec, .. }
                        if spec.dilation == 1 && (!spec.transposed || spec.stride == 1));
                match Model::from_bytes(&b) {
                    Ok(m) => {
                        assert!(allowed, "{spec:?} node {i} code {code} accepted");
                        assert_eq!(m.layer(i).unwrap().layout(), WeightLayout::Columns);
                        // What parses runs (the values are other weights, not an error).
                        let input = frame(&m, 0, 1);
                        let want = crcs::<Reference>(&b, &input);
                        assert_eq!(crcs::<Optimized>(&b, &input), want);
                    }
                    Err(e) => {
                        assert!(!allowed, "{spec:?} node {i} code {code}: {e}");
                        assert_eq!(e, BlobError::BadWeightLayout { node: i, code });
                    }
                }
            }
        }
    }
}
