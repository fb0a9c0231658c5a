//! The runners' accessors return typed errors where they used to panic (issue 24, reviewer
//! finding 7): [`Runner::tensor`] on an index past the last tensor, and
//! [`StreamRunner::run_rows`]: rows in order, a sink's error ends the run.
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
fn streamed_rows_come_in_order_and_a_sink_error_ends_the_run() {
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
    let out = g.output_shape();
    let mut maps = [vec![], vec![], vec![], vec![]];
    let mut ys = vec![];
    s.run_rows(&f, |y, rows| {
        ys.push(y);
        for (m, row) in maps.iter_mut().zip(rows) {
            assert_eq!(row.len(), out.w);
            m.extend_from_slice(row);
        }
        Ok::<(), RunError>(())
    })
    .unwrap();
    assert_eq!(ys, (0..out.h).collect::<Vec<_>>());
    for head in Head::ALL {
        assert_eq!(maps[head as usize], r.output(head), "{head:?}");
    }
    // A sink error stops the run at that row and comes back as it was.
    #[derive(Debug, PartialEq)]
    enum Mine {
        Stop(usize),
        Run(RunError),
    }
    impl From<RunError> for Mine {
        fn from(e: RunError) -> Self {
            Mine::Run(e)
        }
    }
    let stop = out.h / 2;
    let mut seen = 0;
    let e = s.run_rows(&f, |y, _| {
        seen += 1;
        if y == stop {
            Err(Mine::Stop(y))
        } else {
            Ok(())
        }
    });
    assert_eq!(e, Err(Mine::Stop(stop)));
    assert_eq!(seen, stop + 1);
    // A frame of the wrong length is the runner's error, through the caller's type.
    let e = s.run_rows(&f[1..], |_, _| Ok::<(), Mine>(()));
    assert_eq!(
        e,
        Err(Mine::Run(RunError::Input {
            found: f.len() - 1,
            expected: f.len()
        }))
    );
}
