/* A ROS 2 tool's view of the sight node through Eclipse Cyclone DDS (C, Debian's cyclonedds-dev),
 * the way rmw_cyclonedds clients see a node: what `ros2 param list/get/set/describe`,
 * rqt_console and a diagnostics monitor do, with rmw_cyclonedds's request/reply layout (a
 * request header in the payload, tests/peers/cyclone_c/rcl_interfaces_srv.idl).
 *
 *     sight_peer_cyclone_params DOMAIN NODE SET_STEPS TASK [TASK_TOPIC]
 *
 * NODE is the node's fully qualified name without the leading '/' (`sight_node`,
 * `arm1/anticipator`). On loopback only, it subscribes to /rosout (rcl's QoS: reliable,
 * transient local, depth 1000) and /diagnostics, waits for the node's parameter services, then
 * lists the parameters, gets `steps`, `checkpoint` and an unknown name, describes `steps`,
 * `sampler` and `checkpoint`, sets `steps` to SET_STEPS and `checkpoint` (read-only), gets
 * `steps` again, publishes TASK on TASK_TOPIC (default /sight/task), and reads /rosout and /diagnostics for a few
 * seconds, then the /parameter_events records of its sets. It prints one JSON object of everything received; the test asserts on it. The peer
 * only fails on set-up errors (no match). */
#include <inttypes.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dds/dds.h"

#include "diagnostic_msgs.h"
#include "rcl_interfaces.h"
#include "rcl_interfaces_srv.h"
#include "std_msgs.h"

#define CONFIG                                                                                     \
  "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"   \
  "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</"           \
  "ParticipantIndex><MaxAutoParticipantIndex>50</MaxAutoParticipantIndex>"                         \
  "<Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>"

/* Seconds a call waits for its reply; diagnostics are read this long. */
#define REPLY_S 10.0
#define DIAG_S 3.6

/* Where the JSON goes (stdout, or a memory stream for the /rosout records). */
static FILE *out;

static double now_s(void) { return (double)dds_time() / 1e9; }

static void check(dds_return_t rc, const char *what) {
  if (rc < 0) {
    fprintf(stderr, "%s: %s\n", what, dds_strretcode(rc));
    exit(1);
  }
}

static int matched(dds_entity_t e, int writer) {
  if (writer) {
    dds_publication_matched_status_t st;
    check(dds_get_publication_matched_status(e, &st), "publication matched status");
    return st.current_count > 0;
  }
  dds_subscription_matched_status_t st;
  check(dds_get_subscription_matched_status(e, &st), "subscription matched status");
  return st.current_count > 0;
}

/* JSON output. */
static void str(const char *s) {
  fputc('"', out);
  for (; s && *s; s++) {
    unsigned char c = (unsigned char)*s;
    if (c == '"' || c == '\\')
      fprintf(out, "\\%c", c);
    else if (c < 0x20)
      fprintf(out, "\\u%04x", c);
    else
      fputc(c, out);
  }
  fputc('"', out);
}

static void value(const rcl_interfaces_msg_dds__ParameterValue_ *v) {
  fprintf(out, "{\"type\":%u,\"bool\":%s,\"integer\":%" PRId64 ",\"double\":%.17g,\"string\":", v->type_,
         v->bool_value_ ? "true" : "false", v->integer_value_, v->double_value_);
  str(v->string_value_);
  fputc('}', out);
}

/* Every request and reply of rmw_cyclonedds starts with this header (serdata.hpp). */
typedef struct {
  uint64_t guid_;
  int64_t seq_;
} Header;

typedef struct {
  const char *name;
  dds_entity_t w, r;
  dds_instance_handle_t ih; /* the request writer's instance handle: the header's guid */
  int64_t seq;
  int foreign; /* replies taken that were not for this client */
} Service;

static dds_entity_t dp;
static dds_qos_t *rel;

static void service(Service *s, const char *node, const char *name, const dds_topic_descriptor_t *req,
                    const dds_topic_descriptor_t *rep) {
  char rq[512], rr[512];
  snprintf(rq, sizeof rq, "rq/%s/%sRequest", node, name);
  snprintf(rr, sizeof rr, "rr/%s/%sReply", node, name);
  dds_entity_t tq = dds_create_topic(dp, req, rq, NULL, NULL);
  dds_entity_t tr = dds_create_topic(dp, rep, rr, NULL, NULL);
  check(tq, rq), check(tr, rr);
  s->name = name;
  s->w = dds_create_writer(dp, tq, rel, NULL);
  s->r = dds_create_reader(dp, tr, rel, NULL);
  check(s->w, "request writer"), check(s->r, "reply reader");
  check(dds_get_instance_handle(s->w, &s->ih), "instance handle");
  s->seq = 0;
  s->foreign = 0;
}

/* Sends `req` (whose header this fills in, as rmw_send_request does) and takes replies until
 * the one for it (as rmw_take_response filters them: the header's guid is this client's) into
 * `rep`, a loaned sample. Returns 1 when it arrived within REPLY_S. */
static int call(Service *s, void *req, void **rep) {
  Header *h = req;
  h->guid_ = s->ih;
  h->seq_ = ++s->seq;
  check(dds_write(s->w, req), "write request");
  double t0 = now_s();
  while (now_s() - t0 < REPLY_S) {
    dds_sample_info_t si;
    void *sample[1] = {NULL};
    while (dds_take(s->r, sample, &si, 1, 1) > 0) {
      const Header *rh = sample[0];
      if (si.valid_data && rh->guid_ == s->ih && rh->seq_ == s->seq) {
        *rep = sample[0];
        return 1;
      }
      if (si.valid_data)
        s->foreign++;
      dds_return_loan(s->r, sample, 1);
      sample[0] = NULL;
    }
    dds_sleepfor(DDS_MSECS(10));
  }
  fprintf(stderr, "%s: no reply within %.0f s\n", s->name, REPLY_S);
  return 0;
}

static void done(Service *s, void *rep) {
  void *sample[1] = {rep};
  dds_return_loan(s->r, sample, 1);
}

static void get(Service *s, const char **names, unsigned n) {
  rcl_interfaces_srv_dds__GetParameters_Request_ q = {
      .names_ = {._maximum = n, ._length = n, ._buffer = (char **)names, ._release = false}};
  void *rep;
  if (!call(s, &q, &rep)) {
    fprintf(out, "null");
    return;
  }
  const rcl_interfaces_srv_dds__GetParameters_Response_ *r = rep;
  fputc('{', out);
  for (unsigned i = 0; i < r->values_._length && i < n; i++) {
    if (i)
      fputc(',', out);
    str(names[i]);
    fputc(':', out);
    value(&r->values_._buffer[i]);
  }
  fputc('}', out);
  done(s, rep);
}

int main(int argc, char **argv) {
  if (argc != 5 && argc != 6) {
    fprintf(stderr, "usage: %s DOMAIN NODE SET_STEPS TASK [TASK_TOPIC]\n", argv[0]);
    return 2;
  }
  out = stdout;
  int domain = atoi(argv[1]);
  const char *node = argv[2];
  long long set_steps = atoll(argv[3]);
  const char *bad_task = argv[4];
  check(dds_create_domain((dds_domainid_t)domain, CONFIG), "create domain");
  dp = dds_create_participant((dds_domainid_t)domain, NULL, NULL);
  check(dp, "create participant");

  /* rmw_qos_profile_services_default: reliable, volatile, keep last 10. */
  rel = dds_create_qos();
  dds_qset_reliability(rel, DDS_RELIABILITY_RELIABLE, DDS_SECS(1));
  dds_qset_durability(rel, DDS_DURABILITY_VOLATILE);
  dds_qset_history(rel, DDS_HISTORY_KEEP_LAST, 10);
  /* What rqt_console asks of /rosout: rcl's profile, so records logged before it started arrive. */
  dds_qos_t *rosout_qos = dds_create_qos();
  dds_qset_reliability(rosout_qos, DDS_RELIABILITY_RELIABLE, DDS_SECS(1));
  dds_qset_durability(rosout_qos, DDS_DURABILITY_TRANSIENT_LOCAL);
  dds_qset_history(rosout_qos, DDS_HISTORY_KEEP_LAST, 1000);

  dds_entity_t t_log = dds_create_topic(dp, &rcl_interfaces_msg_dds__Log__desc, "rt/rosout", NULL, NULL);
  dds_entity_t t_diag =
      dds_create_topic(dp, &diagnostic_msgs_msg_dds__DiagnosticArray__desc, "rt/diagnostics", NULL, NULL);
  char task_topic[512];
  snprintf(task_topic, sizeof task_topic, "rt%s", argc == 6 ? argv[5] : "/sight/task");
  dds_entity_t t_task = dds_create_topic(dp, &std_msgs_msg_dds__String__desc, task_topic, NULL, NULL);
  dds_entity_t t_ev =
      dds_create_topic(dp, &rcl_interfaces_msg_dds__ParameterEvent__desc, "rt/parameter_events", NULL, NULL);
  check(t_ev, "topic rt/parameter_events");
  /* rclcpp's parameter event subscriptions: reliable, volatile (rmw_qos_profile_parameter_events). */
  dds_entity_t ev_r = dds_create_reader(dp, t_ev, rel, NULL);
  check(ev_r, "parameter event reader");
  check(t_log, "topic rt/rosout"), check(t_diag, "topic rt/diagnostics"), check(t_task, task_topic);
  dds_entity_t log_r = dds_create_reader(dp, t_log, rosout_qos, NULL);
  dds_entity_t diag_r = dds_create_reader(dp, t_diag, rel, NULL);
  dds_entity_t task_w = dds_create_writer(dp, t_task, rel, NULL);
  check(log_r, "rosout reader"), check(diag_r, "diagnostics reader"), check(task_w, "task writer");

  Service list, getp, setp, desc;
  service(&list, node, "list_parameters", &rcl_interfaces_srv_dds__ListParameters_Request__desc,
          &rcl_interfaces_srv_dds__ListParameters_Response__desc);
  service(&getp, node, "get_parameters", &rcl_interfaces_srv_dds__GetParameters_Request__desc,
          &rcl_interfaces_srv_dds__GetParameters_Response__desc);
  service(&setp, node, "set_parameters", &rcl_interfaces_srv_dds__SetParameters_Request__desc,
          &rcl_interfaces_srv_dds__SetParameters_Response__desc);
  service(&desc, node, "describe_parameters", &rcl_interfaces_srv_dds__DescribeParameters_Request__desc,
          &rcl_interfaces_srv_dds__DescribeParameters_Response__desc);
  Service *all[4] = {&list, &getp, &setp, &desc};

  /* As rclpy's wait_for_service: both ends of every service matched. */
  double t0 = now_s();
  for (;;) {
    int ok = matched(diag_r, 0) && matched(task_w, 1) && matched(ev_r, 0);
    for (int i = 0; i < 4; i++)
      ok = ok && matched(all[i]->w, 1) && matched(all[i]->r, 0);
    if (ok)
      break;
    if (now_s() - t0 > 60.0) {
      fprintf(stderr, "no match with the node's services, /diagnostics or /parameter_events within 60 s\n");
      return 1;
    }
    dds_sleepfor(DDS_MSECS(50));
  }
  /* /rosout may be off (--disable-rosout-logs): a few seconds more for its writer, no more. */
  for (double t1 = now_s(); !matched(log_r, 0) && now_s() - t1 < 3.0;)
    dds_sleepfor(DDS_MSECS(50));

  fprintf(out, "{\"list\":");
  {
    rcl_interfaces_srv_dds__ListParameters_Request_ q = {.depth_ = 0};
    void *rep;
    if (call(&list, &q, &rep)) {
      const rcl_interfaces_srv_dds__ListParameters_Response_ *r = rep;
      fputc('[', out);
      for (unsigned i = 0; i < r->result_.names_._length; i++) {
        if (i)
          fputc(',', out);
        str(r->result_.names_._buffer[i]);
      }
      fputc(']', out);
      done(&list, rep);
    } else
      fprintf(out, "null");
  }

  const char *before[3] = {"steps", "checkpoint", "no_such_parameter"};
  fprintf(out, ",\"get_before\":");
  get(&getp, before, 3);

  fprintf(out, ",\"describe\":");
  {
    const char *names[3] = {"steps", "sampler", "checkpoint"};
    rcl_interfaces_srv_dds__DescribeParameters_Request_ q = {
        .names_ = {._maximum = 3, ._length = 3, ._buffer = (char **)names, ._release = false}};
    void *rep;
    if (call(&desc, &q, &rep)) {
      const rcl_interfaces_srv_dds__DescribeParameters_Response_ *r = rep;
      fputc('[', out);
      for (unsigned i = 0; i < r->descriptors_._length; i++) {
        const rcl_interfaces_msg_dds__ParameterDescriptor_ *d = &r->descriptors_._buffer[i];
        fprintf(out, "%s{\"name\":", i ? "," : "");
        str(d->name_);
        fprintf(out, ",\"type\":%u,\"read_only\":%s,\"description\":", d->type_, d->read_only_ ? "true" : "false");
        str(d->description_);
        fprintf(out, ",\"additional_constraints\":");
        str(d->additional_constraints_);
        if (d->integer_range_._length)
          fprintf(out, ",\"integer_range\":[%" PRId64 ",%" PRId64 ",%" PRIu64 "]", d->integer_range_._buffer[0].from_value_,
                 d->integer_range_._buffer[0].to_value_, d->integer_range_._buffer[0].step_);
        fputc('}', out);
      }
      fputc(']', out);
      done(&desc, rep);
    } else
      fprintf(out, "null");
  }

  fprintf(out, ",\"set\":");
  {
    rcl_interfaces_msg_dds__Parameter_ ps[2] = {
        {.name_ = "steps", .value_ = {.type_ = 2, .integer_value_ = set_steps}},
        {.name_ = "checkpoint", .value_ = {.type_ = 4, .string_value_ = "/elsewhere"}}};
    for (int i = 0; i < 2; i++) {
      if (!ps[i].value_.string_value_)
        ps[i].value_.string_value_ = "";
    }
    rcl_interfaces_srv_dds__SetParameters_Request_ q = {
        .parameters_ = {._maximum = 2, ._length = 2, ._buffer = ps, ._release = false}};
    void *rep;
    if (call(&setp, &q, &rep)) {
      const rcl_interfaces_srv_dds__SetParameters_Response_ *r = rep;
      fputc('[', out);
      for (unsigned i = 0; i < r->results_._length; i++) {
        fprintf(out, "%s{\"successful\":%s,\"reason\":", i ? "," : "", r->results_._buffer[i].successful_ ? "true" : "false");
        str(r->results_._buffer[i].reason_);
        fputc('}', out);
      }
      fputc(']', out);
      done(&setp, rep);
    } else
      fprintf(out, "null");
  }

  const char *after[1] = {"steps"};
  fprintf(out, ",\"get_after\":");
  get(&getp, after, 1);

  /* A task the node does not know: it refuses it with a warning, which /rosout must carry. */
  std_msgs_msg_dds__String_ task = {.data_ = (char *)bad_task};
  check(dds_write(task_w, &task), "write task");

  /* /diagnostics for DIAG_S, /rosout until then and until a WARN record arrived (10 s at most). */
  fprintf(out, ",\"diagnostics\":[");
  int nd = 0, warned = 0;
  t0 = now_s();
    char *logs = NULL;
  size_t logs_len = 0;
  FILE *lf = open_memstream(&logs, &logs_len);
  int nl = 0;
  while (now_s() - t0 < DIAG_S || (!warned && now_s() - t0 < 10.0)) {
    dds_sample_info_t si;
    void *sample[1] = {NULL};
    while (dds_take(diag_r, sample, &si, 1, 1) > 0) {
      const diagnostic_msgs_msg_dds__DiagnosticArray_ *m = sample[0];
      if (si.valid_data)
        for (unsigned i = 0; i < m->status_._length; i++) {
          const diagnostic_msgs_msg_dds__DiagnosticStatus_ *s = &m->status_._buffer[i];
          fprintf(out, "%s{\"arrival\":%.3f,\"stamp\":[%d,%u],\"level\":%u,\"name\":", nd++ ? "," : "", now_s(),
                 m->header_.stamp_.sec_, m->header_.stamp_.nanosec_, s->level_);
          str(s->name_);
          fprintf(out, ",\"message\":");
          str(s->message_);
          fprintf(out, ",\"hardware_id\":");
          str(s->hardware_id_);
          fputc('}', out);
        }
      dds_return_loan(diag_r, sample, 1);
      sample[0] = NULL;
    }
    while (dds_take(log_r, sample, &si, 1, 1) > 0) {
      const rcl_interfaces_msg_dds__Log_ *l = sample[0];
      if (si.valid_data) {
        /* Into a memory stream: stdout is in the middle of the diagnostics array. */
        FILE *o = out;
        out = lf;
        fprintf(out, "%s{\"level\":%u,\"name\":", nl++ ? "," : "", l->level_);
        str(l->name_);
        fprintf(out, ",\"msg\":");
        str(l->msg_);
        fprintf(out, ",\"stamp\":[%d,%u]}", l->stamp_.sec_, l->stamp_.nanosec_);
        out = o;
        if (l->level_ == 30)
          warned = 1;
      }
      dds_return_loan(log_r, sample, 1);
      sample[0] = NULL;
    }
    dds_sleepfor(DDS_MSECS(20));
  }
  fclose(lf);
  fprintf(out, "],\"rosout\":[%s]", logs ? logs : "");
  free(logs);

  /* The set's /parameter_events record(s): node and changed parameters. */
  fprintf(out, ",\"parameter_events\":[");
  {
    dds_sample_info_t si;
    void *sample[1] = {NULL};
    int ne = 0;
    while (dds_take(ev_r, sample, &si, 1, 1) > 0) {
      const rcl_interfaces_msg_dds__ParameterEvent_ *e = sample[0];
      if (si.valid_data) {
        fprintf(out, "%s{\"node\":", ne++ ? "," : "");
        str(e->node_);
        fprintf(out, ",\"changed\":{");
        for (unsigned i = 0; i < e->changed_parameters_._length; i++) {
          fprintf(out, "%s", i ? "," : "");
          str(e->changed_parameters_._buffer[i].name_);
          fputc(':', out);
          value(&e->changed_parameters_._buffer[i].value_);
        }
        fprintf(out, "}}");
      }
      dds_return_loan(ev_r, sample, 1);
      sample[0] = NULL;
    }
  }
  fputc(']', out);
  fprintf(out, ",\"foreign_replies\":%d}\n", list.foreign + getp.foreign + setp.foreign + desc.foreign);
  dds_delete(dp);
  return 0;
}
