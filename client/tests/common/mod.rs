//! What the layout tests share: every wire struct with all its fields, in layout order.

/// Invoke `$m! { Struct { field, … } … }` with every wire struct of `lsogp_client::wire` and
/// all its fields, so the tests that compare layouts (with the C header, with PROTOCOL.md)
/// list them once. The compiler checks that each field exists; a test checks that none is
/// left out.
macro_rules! with_wire_structs {
    ($m:ident) => {
        $m! {
            Sample { version, dx, dy, reserved, stream_id, seq, timestamp_ns, x, y }
            Request { version, kind, dx, reserved, stream_id, min_learned_seq, wait_ns, x }
            WireStats {
                received, learned, rejected, dropped, requests, bad_requests, leaves,
                basis_points, depth, uptime_ns, input_dim, output_dim, request_p50_ns,
                request_p99_ns, request_max_ns, wait_mode, duplicates, evicted_streams,
                surprise_recent, surprise_long, surprise_last, surprise_worst_leaf,
                surprised_leaves, forgetting_steps, model_forgets, max_basis_points, reclaimed,
                reclaimed_points, snapshots, snapshot_stall_p50_ns, snapshot_stall_p99_ns,
                snapshot_stall_max_ns, journal_bytes, journal_records, journal_fsyncs,
                journal_fsync_p99_ns, journal_since_fsync_ns,
            }
            Response {
                version, status, kind, dx, dy, text_len, learned_total, stream_seq, server_ns,
                mean, var, jacobian, var_grad, stats, held_ns, learn_ns,
            }
            BatchHeader { version, status, n, dx, dy, reserved, learned_total, server_ns }
            IngestHeader {
                version, status, n, dx, dy, reserved, stream_id, first_seq, learned, rejected,
                duplicates, learned_total, server_ns,
            }
        }
    };
}
