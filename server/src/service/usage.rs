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
    groups.extend(group("day", &s.by_day));
    pb::UsageReport {
        tenant_id,
        episode_id,
        totals: Some(totals(&s.totals)),
        groups,
    }
}

impl super::Core {
    /// The caller's configured budgets with what is spent and left of each (read-only:
    /// the figures come from the ledger, as the budgets' own accounts are seeded).
    pub async fn budgets(
        &self,
        tenant: &crate::tenants::Tenant,
    ) -> Result<pb::BudgetReport, crate::error::ServiceError> {
        let budget = self.models.tenant_budget(&tenant.id);
        let day_start = (super::now_s() / 86_400.0).floor() * 86_400.0;
        let filter = |since: Option<f64>| crate::model::UsageFilter {
            tenant: Some(tenant.id.clone()),
            since: since.map(|s| std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(s)),
            ..Default::default()
        };
        let (day_f, total_f) = (filter(Some(day_start)), filter(None));
        let models = self.models.clone();
        let (day, total) = tokio::task::spawn_blocking(move || {
            Ok::<_, crate::model::ModelError>((models.usage(&day_f)?, models.usage(&total_f)?))
        })
        .await
        .map_err(|e| crate::error::ServiceError::internal_from("budget task", e))?
        .map_err(super::model_error)?;
        let tokens = |t: &UsageTotals| t.input_tokens.saturating_add(t.output_tokens) as f64;
        let state = |name: &str, limit: f64, spent: f64| pb::BudgetState {
            name: name.into(),
            limit,
            spent,
            left: (limit - spent).max(0.0),
        };
        let mut budgets = Vec::new();
        for (scope, limits, spent) in [
            ("daily", budget.daily, &day.totals),
            ("total", budget.total, &total.totals),
        ] {
            if let Some(usd) = limits.usd {
                budgets.push(state(&format!("{scope}_usd"), usd, spent.cost.usd()));
            }
            if let Some(t) = limits.tokens {
                budgets.push(state(&format!("{scope}_tokens"), t as f64, tokens(spent)));
            }
        }
        Ok(pb::BudgetReport {
            tenant_id: tenant.id.clone(),
            budgets,
        })
    }
}
