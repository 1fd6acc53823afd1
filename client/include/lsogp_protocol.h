/*
 * lsogp wire protocol, version 5: the payload types of the lsogp learner service for C and C++
 * iceoryx2 clients. The meaning of every field, the services and their settings are in
 * client/PROTOCOL.md; this header mirrors client/src/wire.rs, and a test
 * (client/tests/c_header.rs) compiles a C program against it with gcc and compares every size,
 * alignment and offset with Rust's.
 *
 * Services for model name N (iceoryx2 0.10, ipc service type). The service creates them
 * with maxima from its --max-clients M (default 16); an opener's maxima are lower bounds, so
 * a client asks for none (only safe overflow must match):
 *   N/samples  publish-subscribe, payload lsogp_Sample (type name "lsogp::Sample"),
 *              M publishers, max subscribers 4, subscriber buffer 4096, history 0,
 *              safe overflow on.
 *   N/query    request-response, request lsogp_Request ("lsogp::Request"), response
 *              lsogp_Response ("lsogp::Response"), M + 2 clients (2 for control
 *              connections), max servers 2, active requests per client 4, response buffer 2.
 *   N/batch    request-response, [double] slices with user header lsogp_BatchHeader
 *              ("lsogp::BatchHeader") on both sides, M clients, otherwise as N/query.
 *   N/ingest   request-response, request a [double] slice with user header
 *              lsogp_IngestHeader ("lsogp::IngestHeader"), response lsogp_IngestHeader,
 *              M + 2 clients, otherwise as N/query.
 *   N/wake     event, 2 (M + 2) notifiers, max listeners 2; notify event id 1 after a sample
 *              and 2 after a request when the service reports wait_mode 1 (event).
 * iceoryx2 matches payload types by type name, size and alignment: use these names when you
 * open the services from C or C++.
 */
#ifndef LSOGP_PROTOCOL_H
#define LSOGP_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define LSOGP_PROTOCOL_VERSION 5u
#define LSOGP_MAX_DX 32
#define LSOGP_MAX_DY 8
#define LSOGP_MAX_BATCH 1024

#define LSOGP_EVENT_SAMPLE 1u
#define LSOGP_EVENT_REQUEST 2u

/* iceoryx2 service settings the service creates (openers' maxima are lower bounds). */
#define LSOGP_DEFAULT_MAX_CLIENTS 16
#define LSOGP_CONTROL_CONNECTIONS 2
#define LSOGP_SAMPLES_MAX_SUBSCRIBERS 4
#define LSOGP_SAMPLES_BUFFER 4096
#define LSOGP_QUERY_MAX_SERVERS 2
#define LSOGP_QUERY_MAX_ACTIVE_REQUESTS 4
#define LSOGP_QUERY_RESPONSE_BUFFER 2
#define LSOGP_WAKE_MAX_LISTENERS 2
/* A batch client's initial slice length, in doubles (the largest request). */
#define LSOGP_BATCH_MAX_SLICE_LEN (LSOGP_MAX_BATCH * LSOGP_MAX_DX)

/* Request kinds. */
#define LSOGP_KIND_PREDICT 1u
#define LSOGP_KIND_JACOBIAN 2u
#define LSOGP_KIND_STATS 3u
#define LSOGP_KIND_SNAPSHOT 4u
#define LSOGP_KIND_RESET 5u
#define LSOGP_KIND_FIT 6u    /* refit the hyperparameters on the service's reservoir */
#define LSOGP_KIND_PARAMS 7u /* the parameters in force as JSON, a page from byte x[0] */
/* Bytes of JSON one LSOGP_KIND_PARAMS answer carries: jacobian then var_grad, as bytes. */
#define LSOGP_PARAMS_PAGE (2 * LSOGP_MAX_DX * LSOGP_MAX_DY * 8)

/* Response statuses. */
#define LSOGP_STATUS_OK 0u
#define LSOGP_STATUS_BAD_VERSION 1u
#define LSOGP_STATUS_UNKNOWN_KIND 2u
#define LSOGP_STATUS_DIMENSION_MISMATCH 3u
#define LSOGP_STATUS_BAD_INPUT 4u
#define LSOGP_STATUS_TIMEOUT 5u
#define LSOGP_STATUS_FAILED 6u

/* One training sample, published on N/samples (360 bytes). */
typedef struct lsogp_Sample {
    uint32_t version;      /* LSOGP_PROTOCOL_VERSION */
    uint32_t dx;           /* input dimension used in x */
    uint32_t dy;           /* output dimension used in y */
    uint32_t reserved;     /* 0 */
    uint64_t stream_id;    /* the sender's stream, non-zero */
    uint64_t seq;          /* 1, 2, 3, ... per stream */
    uint64_t timestamp_ns; /* sender's monotonic clock, informational */
    double x[LSOGP_MAX_DX];
    double y[LSOGP_MAX_DY];
} lsogp_Sample;

/* A query on N/query (296 bytes). */
typedef struct lsogp_Request {
    uint32_t version;         /* LSOGP_PROTOCOL_VERSION */
    uint32_t kind;            /* LSOGP_KIND_* */
    uint32_t dx;              /* input dimension used in x */
    uint32_t reserved;        /* 0 */
    uint64_t stream_id;       /* stream to wait for, 0 for none */
    uint64_t min_learned_seq; /* answer once stream_id is processed up to this seq */
    uint64_t wait_ns;         /* the longest the service holds the request for that */
    double x[LSOGP_MAX_DX];
} lsogp_Request;

/* Service counters and the model's surprise gauge (296 bytes). */
typedef struct lsogp_WireStats {
    uint64_t received;
    uint64_t learned;
    uint64_t rejected;
    uint64_t dropped;
    uint64_t requests;
    uint64_t bad_requests;
    uint64_t leaves;       /* stats responses only */
    uint64_t basis_points; /* stats responses only */
    uint64_t depth;        /* stats responses only */
    uint64_t uptime_ns;
    uint64_t input_dim;
    uint64_t output_dim;
    uint64_t request_p50_ns; /* stats responses only */
    uint64_t request_p99_ns; /* stats responses only */
    uint64_t request_max_ns; /* stats responses only */
    uint64_t wait_mode;      /* 0 spin, 1 event */
    uint64_t duplicates;     /* samples whose seq was not above their stream's last */
    uint64_t evicted_streams; /* streams dropped from the table (--max-streams) */
    double surprise_recent;     /* stats only: mean squared standardised residual, recent */
    double surprise_long;       /* stats only: the same, long run */
    double surprise_last;       /* stats only: the same, last sample */
    double surprise_worst_leaf; /* stats only: the largest recent one of any leaf */
    uint64_t surprised_leaves;  /* stats only: leaves whose recent surprise is high */
    uint64_t forgetting_steps;  /* stats only: back-to-prior steps of single leaves */
    uint64_t model_forgets;     /* stats only: model-wide back-to-prior steps */
    uint64_t max_basis_points;  /* the model's memory budget (0: unbounded) */
    uint64_t reclaimed;         /* stats only: times room was made at the budget */
    uint64_t reclaimed_points;  /* stats only: basis points given up for room */
    uint64_t snapshots;         /* snapshots written */
    uint64_t snapshot_stall_p50_ns; /* stats only: learning-thread work per snapshot, median */
    uint64_t snapshot_stall_p99_ns; /* the same, 99th percentile */
    uint64_t snapshot_stall_max_ns; /* the same, maximum */
    uint64_t journal_bytes;     /* the sample journal's live segments (0: none) */
    uint64_t journal_records;   /* journal records since the last durable snapshot */
    uint64_t journal_fsyncs;    /* stats only: journal flushes so far */
    uint64_t journal_fsync_p99_ns;   /* stats only: flush time, 99th percentile */
    uint64_t journal_since_fsync_ns; /* stats only: since the last flush (UINT64_MAX: none) */
} lsogp_WireStats;

/* The answer to an lsogp_Request (4584 bytes). */
typedef struct lsogp_Response {
    uint32_t version;
    uint32_t status; /* LSOGP_STATUS_* */
    uint32_t kind;   /* the request's kind */
    uint32_t dx;     /* model input dimension */
    uint32_t dy;     /* model output dimension */
    uint32_t text_len; /* LSOGP_KIND_PARAMS: bytes of the whole JSON text; else 0 */
    uint64_t learned_total;
    uint64_t stream_seq; /* processed seq of the request's stream_id */
    uint64_t server_ns;  /* receive to answer */
    double mean[LSOGP_MAX_DY];
    double var[LSOGP_MAX_DY];                     /* latent variance */
    double jacobian[LSOGP_MAX_DY * LSOGP_MAX_DX]; /* dy x dx row-major: [j*dx + i] */
    double var_grad[LSOGP_MAX_DY * LSOGP_MAX_DX]; /* dy x dx row-major */
    lsogp_WireStats stats;
    uint64_t held_ns;  /* time held until stream_id reached min_learned_seq */
    uint64_t learn_ns; /* service time learning sample stream_seq */
} lsogp_Response;

/* User header of N/batch requests and responses (40 bytes). */
typedef struct lsogp_BatchHeader {
    uint32_t version;
    uint32_t status; /* responses */
    uint32_t n;      /* points */
    uint32_t dx;
    uint32_t dy; /* responses */
    uint32_t reserved;
    uint64_t learned_total; /* responses */
    uint64_t server_ns;     /* responses */
} lsogp_BatchHeader;

/* User header of N/ingest requests (payload: n rows of dx inputs then dy outputs), and the
 * whole response (80 bytes). Row i has seq first_seq + i of stream_id. */
typedef struct lsogp_IngestHeader {
    uint32_t version;
    uint32_t status; /* responses */
    uint32_t n;      /* rows, at most LSOGP_MAX_BATCH */
    uint32_t dx;
    uint32_t dy;
    uint32_t reserved;
    uint64_t stream_id;
    uint64_t first_seq;
    uint64_t learned;       /* responses */
    uint64_t rejected;      /* responses */
    uint64_t duplicates;    /* responses */
    uint64_t learned_total; /* responses */
    uint64_t server_ns;     /* responses */
} lsogp_IngestHeader;

#ifdef __cplusplus
}
#define LSOGP_STATIC_ASSERT(c, m) static_assert(c, m)
#else
#define LSOGP_STATIC_ASSERT(c, m) _Static_assert(c, m)
#endif

/* The layouts of client/PROTOCOL.md. */
LSOGP_STATIC_ASSERT(sizeof(lsogp_Sample) == 360, "lsogp_Sample is 360 bytes");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Sample, x) == 40, "lsogp_Sample.x at 40");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Sample, y) == 296, "lsogp_Sample.y at 296");
LSOGP_STATIC_ASSERT(sizeof(lsogp_Request) == 296, "lsogp_Request is 296 bytes");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Request, x) == 40, "lsogp_Request.x at 40");
LSOGP_STATIC_ASSERT(sizeof(lsogp_WireStats) == 296, "lsogp_WireStats is 296 bytes");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Response, mean) == 48, "lsogp_Response.mean at 48");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Response, stats) == 4272, "lsogp_Response.stats at 4272");
LSOGP_STATIC_ASSERT(offsetof(lsogp_Response, held_ns) == 4568, "lsogp_Response.held_ns at 4568");
LSOGP_STATIC_ASSERT(sizeof(lsogp_Response) == 4584, "lsogp_Response is 4584 bytes");
LSOGP_STATIC_ASSERT(sizeof(lsogp_BatchHeader) == 40, "lsogp_BatchHeader is 40 bytes");
LSOGP_STATIC_ASSERT(sizeof(lsogp_IngestHeader) == 80, "lsogp_IngestHeader is 80 bytes");

#endif /* LSOGP_PROTOCOL_H */
