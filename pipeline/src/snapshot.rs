//! Policy snapshots: the online Q-network as bytes for `<run>/policy`.
//!
//! Layout: little-endian `f32` tensors back to back, in this order: the normaliser's mean
//! and inverse standard deviation (`OBS_DIM` each), then each layer's weight (row-major
//! `[n_out][n_in]`) and bias. Both sides know the architecture (`[dqn] hidden`), so the
//! header's byte length and tensor count are enough to refuse a mismatch, and its checksum
//! catches a torn or foreign payload.

use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::{checksum_words, schema_fingerprint, PolicyHeader};

use super::PipeError;
use hvacrl_learner::dqn::QNetwork;
use hvacrl_learner::qhead::Head;

/// Bytes of a snapshot of `net`.
pub fn snapshot_len(net: &QNetwork) -> usize {
    4 * (net.norm.mean.len()
        + net.norm.inv_std.len()
        + net
            .mlp
            .layers
            .iter()
            .map(|l| l.w.len() + l.b.len())
            .sum::<usize>())
}

/// Bytes of a snapshot of a Q-network with these hidden layers and head (`[dqn] hidden`,
/// `[dqn] head`), without building one.
pub fn snapshot_len_for(hidden: &[usize], head: Head) -> usize {
    let sizes = QNetwork::layer_sizes(hidden, head);
    let params: usize = sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum();
    4 * (2 * OBS_DIM + params)
}

fn tensors(net: &QNetwork) -> Vec<&[f32]> {
    let mut t: Vec<&[f32]> = vec![&net.norm.mean, &net.norm.inv_std];
    for l in &net.mlp.layers {
        t.push(&l.w);
        t.push(&l.b);
    }
    t
}

/// Write `net` into `out` (cleared first) and return its header fields (the caller sets
/// the counters).
pub fn encode(net: &QNetwork, version: u64, run_tag: u64, out: &mut Vec<u8>) -> PolicyHeader {
    out.clear();
    out.reserve(snapshot_len(net));
    let ts = tensors(net);
    for t in &ts {
        for v in t.iter() {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    PolicyHeader {
        schema_fingerprint: schema_fingerprint(),
        version,
        byte_len: out.len() as u64,
        checksum: checksum_words(out),
        transitions_consumed: 0,
        updates: 0,
        run_tag,
        tensor_count: ts.len() as u32,
        flags: 0,
    }
}

/// Overwrite `net`'s parameters with a snapshot's, after checking that it is whole, of
/// this schema and of this architecture.
pub fn decode_into(h: &PolicyHeader, bytes: &[u8], net: &mut QNetwork) -> Result<(), PipeError> {
    let bad = |why: String| PipeError::Snapshot(format!("policy snapshot {}: {why}", h.version));
    hvacrl_schema::check_fingerprint(h.schema_fingerprint).map_err(|e| bad(e.to_string()))?;
    let want = snapshot_len(net);
    let want_tensors = 2 + 2 * net.mlp.layers.len();
    if bytes.len() != want || h.byte_len as usize != want || h.tensor_count as usize != want_tensors
    {
        return Err(bad(format!(
            "{} bytes in {} tensors (header: {} bytes), this worker's network needs {want} bytes in {want_tensors}: \
             learner and workers must use the same [dqn] hidden and head",
            bytes.len(),
            h.tensor_count,
            h.byte_len
        )));
    }
    if checksum_words(bytes) != h.checksum {
        return Err(bad("checksum mismatch (torn or foreign payload)".into()));
    }
    let mut chunks = bytes.chunks_exact(4).map(|c| {
        let mut b = [0u8; 4];
        b.copy_from_slice(c);
        f32::from_le_bytes(b)
    });
    let mut fill = |dst: &mut [f32]| {
        for (d, s) in dst.iter_mut().zip(&mut chunks) {
            *d = s;
        }
    };
    fill(&mut net.norm.mean);
    fill(&mut net.norm.inv_std);
    for l in &mut net.mlp.layers {
        fill(&mut l.w);
        fill(&mut l.b);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_learner::dqn::Normalizer;
    use hvacrl_schema::Rng;

    #[test]
    fn round_trip_and_refusals() {
        let mut rng = Rng::seed_from_u64(1);
        let net = QNetwork::new(&[8], Head::Joint, Normalizer::identity(), &mut rng);
        let mut other = QNetwork::new(&[8], Head::Joint, Normalizer::identity(), &mut rng);
        assert_ne!(net, other);
        let mut buf = Vec::new();
        let h = encode(&net, 7, 0, &mut buf);
        assert_eq!(buf.len(), snapshot_len(&net));
        assert_eq!(snapshot_len_for(&[8], Head::Joint), snapshot_len(&net));
        decode_into(&h, &buf, &mut other).unwrap();
        assert_eq!(net, other);
        let mut torn = buf.clone();
        torn[100] ^= 1;
        let e = decode_into(&h, &torn, &mut other).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        let mut wide = QNetwork::new(&[16], Head::Joint, Normalizer::identity(), &mut rng);
        let e = decode_into(&h, &buf, &mut wide).unwrap_err().to_string();
        assert!(e.contains("[dqn] hidden"), "{e}");
        // A factored network round-trips, and a joint snapshot does not load into one.
        let fnet = QNetwork::new(&[8], Head::Factored, Normalizer::identity(), &mut rng);
        let mut fother = QNetwork::new(&[8], Head::Factored, Normalizer::identity(), &mut rng);
        let fh = encode(&fnet, 8, 0, &mut buf);
        assert_eq!(snapshot_len_for(&[8], Head::Factored), snapshot_len(&fnet));
        decode_into(&fh, &buf, &mut fother).unwrap();
        assert_eq!(fnet, fother);
        let e = decode_into(
            &h,
            &{
                let mut b = Vec::new();
                encode(&net, 7, 0, &mut b);
                b
            },
            &mut fother,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("head"), "{e}");
    }
}
