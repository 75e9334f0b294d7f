//! Mapping the ledger's sums to the `lavira.v1` usage messages.

use std::time::{Duration, UNIX_EPOCH};

use lavira_proto::v1;

use super::ledger::{UsageFilter, UsageGroup, UsageSummary, UsageTotals};

impl From<&UsageTotals> for v1::UsageTotals {
    fn from(t: &UsageTotals) -> Self {
        v1::UsageTotals {
            calls: t.calls,
            cache_hits: t.cache_hits,
            input_tokens: t.input_tokens,
            cached_input_tokens: t.cached_input_tokens,
            output_tokens: t.output_tokens,
            cost_usd: t.cost.usd(),
            calls_without_usage: t.calls_without_usage,
        }
    }
}

fn groups(prefix: &str, gs: &[UsageGroup]) -> impl Iterator<Item = v1::UsageGroup> {
    gs.iter().map(move |g| v1::UsageGroup {
        key: format!("{prefix}={}", g.key),
        totals: Some(v1::UsageTotals::from(&g.totals)),
    })
}

impl UsageSummary {
    /// The `UsageReport` of a summary: totals, and groups keyed `episode=<id>`,
    /// `tenant=<id>`, `model=<name>`, `stage=<name>`, `profile=<name>`.
    pub fn to_report(&self, tenant_id: &str, episode_id: &str) -> v1::UsageReport {
        let groups = groups("episode", &self.by_episode)
            .chain(groups("tenant", &self.by_tenant))
            .chain(groups("model", &self.by_model))
            .chain(groups("stage", &self.by_stage))
            .chain(groups("profile", &self.by_profile))
            .collect();
        v1::UsageReport {
            tenant_id: tenant_id.to_owned(),
            episode_id: episode_id.to_owned(),
            totals: Some(v1::UsageTotals::from(&self.totals)),
            groups,
        }
    }
}

impl UsageFilter {
    /// A filter from `GetUsageRequest` fields once the caller has decided which tenant
    /// may be seen (`tenant`); empty episode and zero times mean unbounded.
    pub fn from_request(tenant: Option<&str>, episode_id: &str, since: f64, until: f64) -> Self {
        let at = |s: f64| {
            (s.is_finite() && s > 0.0)
                .then(|| Duration::try_from_secs_f64(s).ok().map(|d| UNIX_EPOCH + d))
                .flatten()
        };
        UsageFilter {
            tenant: tenant.map(str::to_owned),
            episode: (!episode_id.is_empty()).then(|| episode_id.to_owned()),
            since: at(since),
            until: at(until),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::model::usage::Cost;

    #[test]
    fn report_keys_and_totals() {
        let t = UsageTotals {
            calls: 3,
            cache_hits: 1,
            input_tokens: 10,
            cost: Cost::from_usd(0.25),
            ..Default::default()
        };
        let s = UsageSummary {
            totals: t,
            by_model: vec![UsageGroup {
                key: "gpt-4o".into(),
                totals: t,
            }],
            ..Default::default()
        };
        let r = s.to_report("t1", "");
        assert_eq!(r.totals.as_ref().unwrap().calls, 3);
        assert_eq!(r.totals.as_ref().unwrap().cost_usd, 0.25);
        assert_eq!(r.groups.len(), 1);
        assert_eq!(r.groups[0].key, "model=gpt-4o");
    }

    #[test]
    fn filter_from_request() {
        let f = UsageFilter::from_request(Some("t"), "", 0.0, 100.0);
        assert_eq!(f.episode, None);
        assert_eq!(f.since, None);
        assert_eq!(f.until, Some(UNIX_EPOCH + Duration::from_secs(100)));
    }
}
