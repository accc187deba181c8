//! Masks computed in the asking thread: a [`ClientTransport`] that answers every request
//! from its source as it is sent (`[mask_service] placement = "worker"`). For the sources
//! that need no model (kNN, full, fixed), a worker computes a mask in less time than a round
//! trip to the service takes, and every worker computes its own in parallel. The answers
//! are what the service would send (the same source, the same response fields), so the
//! client's statistics and fallbacks work unchanged.

use std::sync::Arc;
use std::time::Duration;

use hvacrl_schema::{Mask, MaskRequest, MaskResponse, MaskStatus};

use crate::client::{ClientTransport, Sent};
use crate::source::MaskSource;

/// Answers from `source`, in the caller's thread.
pub struct LocalTransport {
    source: Arc<dyn MaskSource>,
    fingerprint: u64,
    ready: Vec<MaskResponse>,
}

impl LocalTransport {
    /// Answer from `source`.
    pub fn new(source: Arc<dyn MaskSource>) -> LocalTransport {
        LocalTransport {
            source,
            fingerprint: hvacrl_schema::schema_fingerprint(),
            ready: Vec::new(),
        }
    }
}

impl ClientTransport for LocalTransport {
    fn send(&mut self, req: &MaskRequest) -> Result<Sent, String> {
        let (mask, status) = if req.schema_fingerprint != self.fingerprint {
            (Mask::FULL, MaskStatus::FingerprintMismatch)
        } else {
            match self.source.mask(&req.obs) {
                Ok(m) => (m, MaskStatus::Ok),
                Err(e) => {
                    tracing::warn!("mask source failed on request {}: {e}", req.request_id);
                    (Mask::FULL, MaskStatus::SourceFailed)
                }
            }
        };
        let mut resp = super::response_to(req, status, &*self.source, self.fingerprint);
        resp.mask = mask.bits();
        self.ready.push(resp);
        Ok(Sent::Queued)
    }

    fn poll(&mut self, out: &mut Vec<MaskResponse>) {
        out.append(&mut self.ready);
    }

    fn abandon(&mut self, request_id: u64) {
        self.ready.retain(|r| r.request_id != request_id);
    }

    fn wait(&mut self, _remaining: Duration) {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::client::{Fallback, MaskClient, MaskQuery};
    use crate::service::ServiceSettings;
    use crate::source::FixedSource;
    use hvacrl_schema::layout::ObsWindow;
    use hvacrl_schema::MaskSourceKind;

    #[test]
    fn answers_what_the_source_says_counted_like_service_answers() {
        let mask = Mask::from_zone_sets([1, 2, 4, 8, 3, 5, 15]).unwrap();
        let settings =
            ServiceSettings::from_config(&hvacrl_config::Config::defaults().mask_service);
        let mut c = MaskClient::new(
            Box::new(LocalTransport::new(Arc::new(FixedSource(mask)))),
            &settings,
            Fallback::Full,
        );
        let obs: ObsWindow = [0.0; hvacrl_schema::layout::OBS_DIM];
        let qs: Vec<MaskQuery> = (0..5)
            .map(|i| MaskQuery {
                env_id: i,
                day_of_year: 220,
                minute_of_day: 540,
                obs: &obs,
            })
            .collect();
        let answers = c.request_many(&qs).unwrap();
        assert_eq!(answers.len(), 5);
        for a in &answers {
            assert_eq!(a.mask, mask);
            assert_eq!(a.source, MaskSourceKind::Fallback, "a fixed source's tag");
            assert_eq!(a.fallback, None);
        }
        let s = c.stats().report();
        assert_eq!((s.requests, s.answered, s.timeouts), (5, 5, 0));
        // Another build's requests are refused as the service refuses them.
        let mut other = MaskClient::new(
            Box::new(LocalTransport::new(Arc::new(FixedSource(mask)))),
            &settings,
            Fallback::Full,
        )
        .with_fingerprint(7);
        assert!(other.request_many(&qs[..1]).is_err());
    }

    #[test]
    fn worker_knn_masks_are_the_services() {
        use crate::service::thread::ThreadService;
        use crate::service::Service;
        let cfg = hvacrl_config::Config::defaults();
        let record = hvacrl_sim::record::Record::load(&hvacrl_sim::record::DataSource::Embedded)
            .expect("record");
        let knn: Arc<dyn MaskSource> =
            Arc::new(crate::factory::knn_source(&cfg, &record).expect("knn"));
        let settings = ServiceSettings::from_config(&cfg.mask_service);
        // The record's windows (held-out days too: states the index has not seen).
        let data = crate::dataset::Dataset::build(&record, &cfg);
        let windows: Vec<ObsWindow> = (0..data.samples.len())
            .step_by(3)
            .map(|i| data.window(i))
            .collect();
        let queries: Vec<MaskQuery> = windows
            .iter()
            .enumerate()
            .map(|(i, obs)| MaskQuery {
                env_id: i as u32 % 16,
                day_of_year: 220,
                minute_of_day: 540,
                obs,
            })
            .collect();
        let service =
            ThreadService::spawn(Service::new(knn.clone(), "knn", None, settings.clone()));
        let mut remote = service.connector().client(Fallback::Full);
        let mut local = MaskClient::new(
            Box::new(LocalTransport::new(knn)),
            &settings,
            Fallback::Full,
        );
        let mut compared = 0;
        for chunk in queries.chunks(8) {
            let a = local.request_many(chunk).expect("local");
            let b = remote.request_many(chunk).expect("service");
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(y.fallback, None, "the service timed out");
                assert_eq!((x.mask, x.source), (y.mask, y.source));
                compared += 1;
            }
        }
        assert!(compared > 500, "{compared} states");
        let _ = service.shutdown();
    }
}
