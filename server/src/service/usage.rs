//! Mapping of the model ledger's summaries to `lavira.v1.UsageReport`.
use crate::model::{UsageGroup, UsageSummary, UsageTotals};
use lavira_proto::v1 as pb;

fn totals(t: &UsageTotals) -> pb::UsageTotals {
    pb::UsageTotals {
        calls: t.calls,
        cache_hits: t.cache_hits,
        input_tokens: t.input_tokens,
        cached_input_tokens: t.cached_input_tokens,
        output_tokens: t.output_tokens,
        cost_usd: t.cost.usd(),
        calls_without_usage: t.calls_without_usage,
        calls_without_cost: t.calls_without_cost,
    }
}

pub fn to_pb(tenant_id: String, episode_id: String, s: &UsageSummary) -> pb::UsageReport {
    let group = |prefix: &str, gs: &[UsageGroup]| -> Vec<pb::UsageGroup> {
        gs.iter()
            .map(|g| pb::UsageGroup {
                key: format!("{prefix}={}", g.key),
                totals: Some(totals(&g.totals)),
            })
            .collect()
    };
    let mut groups = group("stage", &s.by_stage);
    groups.extend(group("model", &s.by_model));
    groups.extend(group("profile", &s.by_profile));
    groups.extend(group("episode", &s.by_episode));
    pb::UsageReport {
        tenant_id,
        episode_id,
        totals: Some(totals(&s.totals)),
        groups,
    }
}
