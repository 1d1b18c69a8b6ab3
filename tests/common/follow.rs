//! Whether a batched member's `metrics.jsonl` follows the run its seed gives alone.

/// Asserts that `batched` (a member's metrics lines) follows `alone` (the lines of the same
/// experiment trained alone with that seed): the same lines, every number within float
/// summation tolerance, throughput and wall-clock aside. `what` names the pair in failures.
pub fn assert_follows(alone: &[serde_json::Value], batched: &[serde_json::Value], what: &str) {
    assert_eq!(alone.len(), batched.len(), "{what}: as many lines");
    for (x, y) in alone.iter().zip(batched) {
        assert_eq!((&x["kind"], &x["step"]), (&y["kind"], &y["step"]), "{what}");
        for (k, v) in x.as_object().unwrap() {
            if k == "steps_per_s" || k == "elapsed_s" || !v.is_f64() {
                continue;
            }
            let (v, w) = (v.as_f64().unwrap(), y[k].as_f64().unwrap());
            assert!(
                (v - w).abs() <= 1e-3 * (1.0 + v.abs()),
                "{what} step {} {k}: alone {v}, batched {w}",
                x["step"]
            );
        }
    }
}
