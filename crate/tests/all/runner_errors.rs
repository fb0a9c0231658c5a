//! The runners' accessors return typed errors where they used to panic (issue 24, reviewer
//! finding 7): [`Runner::tensor`] on an index past the last tensor, and
//! [`StreamRunner::copy_output`] on a buffer of another length than an output map.
#![cfg(feature = "std")] // the writer builds the test blob

use crate::blob_common::*;
use eca_grasp::arena::align_arena;
use eca_grasp::blob::Model;
use eca_grasp::graph::Head;
use eca_grasp::plan::plan;
use eca_grasp::runner::{RunError, Runner};
use eca_grasp::stream::{stream_plan, StreamRunner};

#[test]
fn tensor_past_the_last_is_an_error() {
    let spec = tiny_specs()[0];
    let blob = random_blob(spec, 4);
    let m = Model::from_bytes(&blob).unwrap();
    let g = *m.graph();
    let mut buf = vec![0u8; plan(&g).bytes() + 16];
    let mut r = Runner::new(m, align_arena(&mut buf)).unwrap();
    r.input_mut().copy_from_slice(&frame(&m, 0, 1));
    r.run().unwrap();
    let count = g.tensor_count();
    assert_eq!(r.tensor(0).unwrap().len(), g.input_shape().len());
    for head in Head::ALL {
        let t = g.outputs()[head as usize];
        assert_eq!(r.tensor(t).unwrap(), r.output(head));
    }
    // Indexing the plan past its last tensor panicked; now an error naming both numbers.
    for t in [count, count + 1, usize::MAX] {
        let e = r.tensor(t).unwrap_err();
        assert_eq!(e, RunError::Tensor { tensor: t, count });
        let msg = e.to_string();
        assert!(
            msg.contains(&t.to_string()) && msg.contains(&count.to_string()),
            "{msg}"
        );
    }
}

#[test]
fn copy_output_of_another_length_is_an_error() {
    let spec = tiny_specs()[1];
    let blob = random_blob(spec, 5);
    let m = Model::from_bytes(&blob).unwrap();
    let g = *m.graph();
    let f = frame(&m, 0, 2);
    let mut buf = vec![0u8; plan(&g).bytes() + 16];
    let mut r = Runner::new(m, align_arena(&mut buf)).unwrap();
    r.input_mut().copy_from_slice(&f);
    r.run().unwrap();
    let sp = stream_plan(&g).unwrap();
    let mut sbuf = vec![0u8; sp.bytes() + 16];
    let mut s = StreamRunner::new(m, &sp, align_arena(&mut sbuf)).unwrap();
    s.run(&f).unwrap();
    let out = g.output_shape();
    let n = out.h * out.w;
    for head in Head::ALL {
        let mut exact = vec![0i8; n];
        s.copy_output(head, &mut exact).unwrap();
        assert_eq!(exact, r.output(head));
        // Longer than h * w panicked (the rows past the last were empty slices); shorter
        // copied a part silently. Both are errors now, and leave the buffer alone.
        for len in [n + 1, n + out.w, 2 * n, n - 1, out.w, 0] {
            let mut wrong = vec![7i8; len];
            assert_eq!(
                s.copy_output(head, &mut wrong),
                Err(RunError::OutputLength {
                    found: len,
                    expected: n
                })
            );
            assert!(wrong.iter().all(|&v| v == 7));
        }
    }
}
